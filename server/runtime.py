"""Running a bundle: the policy a batcher calls, on onnxruntime (the default), onnxruntime's CUDA execution provider
(``cuda``, the ``cuda`` extra: onnxruntime-gpu) or OpenVINO (``DPAG_RUNTIME``).

``server.bundle`` is the format (files, manifest, checks); this module turns a verified bundle into
``predict(obs, noise, num_steps, prefixes) -> actions`` with the numpy sampler of ``server.sampler``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from client.protocol import prefix_rows
from server import sampler
from server.bundle import NOISE_PRED, OBS_ENCODER, Bundle, BundleError, read_bundle
from server.config import RUNTIMES


def default_intra_op_threads() -> int:
    """Half the cores, at least 1, at most 4: leaves room for the event loop and Zenoh on small machines."""
    return max(1, min(4, (os.cpu_count() or 2) // 2))


class OrtPolicy:
    """A bundle made runnable on onnxruntime: observations + noise -> unnormalised action chunks.

    ``predict(obs, noise, num_steps)``: ``obs`` maps every obs key to (B, n_obs_steps, *shape) (cast to the
    spec dtype), ``noise`` is float32 (B, n_noise, horizon, action_dim) as :meth:`noise` draws it (n_noise = K
    for DDPM, 1 for DDIM, n for a student's n steps: :func:`server.sampler.n_noise`); returns float32
    (B, horizon, action_dim) in the env's units.  Thread-safe (onnxruntime sessions are).
    """

    def __init__(
        self,
        bundle: Bundle | os.PathLike | str,
        *,
        intra_op_threads: int | None = None,
        inter_op_threads: int = 1,
        cuda: bool = False,
    ):
        import onnxruntime as ort

        if cuda and (refused := cuda_refusal()):
            raise BundleError(refused)
        self.bundle = bundle if isinstance(bundle, Bundle) else read_bundle(bundle)
        b = self.bundle
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(intra_op_threads or default_intra_op_threads())
        so.inter_op_num_threads = int(inter_op_threads)
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if cuda else ["CPUExecutionProvider"]
        try:
            self._enc = ort.InferenceSession(str(b.path / OBS_ENCODER), sess_options=so, providers=providers)
            self._eps = ort.InferenceSession(str(b.path / NOISE_PRED), sess_options=so, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types for bad graphs
            raise BundleError(f"{b.path}: onnxruntime cannot load the graphs: {e}") from None
        if cuda and "CUDAExecutionProvider" not in self._eps.get_providers():
            # onnxruntime falls back to the CPU when the CUDA provider cannot start (no device, no CUDA libraries)
            raise BundleError(f"{b.path}: DPAG_RUNTIME=cuda, but onnxruntime could not start its CUDA provider here")
        self._check_io()
        self._init_sampling()

    def _init_sampling(self) -> None:
        b = self.bundle
        sch = b.meta["scheduler"]
        self.ac = sampler.alphas_cumprod(sch["num_train_timesteps"])
        self.student = b.student
        self.clip_sample = sch["clip_sample"]
        self.clip_range = float(sch["clip_sample_range"])
        scale, offset, self.action_reference = b.action_decoding
        shape = (b.horizon, b.action_dim)
        self.scale, self.offset = (np.broadcast_to(a.astype(np.float32), shape) for a in (scale, offset))
        self._dtypes = {k: np.dtype(s["dtype"]) for k, s in b.obs_spec.items()}

    def _check_io(self) -> None:
        p = self.bundle.path
        enc_in = {i.name for i in self._enc.get_inputs()}
        if enc_in != set(self.bundle.obs_spec):
            raise BundleError(
                f"{p}: {OBS_ENCODER} inputs {sorted(enc_in)} differ from obs_spec keys {sorted(self.bundle.obs_spec)}"
            )
        if "global_cond" not in {o.name for o in self._enc.get_outputs()}:
            raise BundleError(f"{p}: {OBS_ENCODER} has no output named global_cond")
        eps_in = {i.name for i in self._eps.get_inputs()}
        if eps_in != {"sample", "timestep", "global_cond"}:
            raise BundleError(f"{p}: {NOISE_PRED} inputs must be sample, timestep, global_cond; got {sorted(eps_in)}")
        if "eps" not in {o.name for o in self._eps.get_outputs()}:
            raise BundleError(f"{p}: {NOISE_PRED} has no output named eps")

    def noise(self, seeds: list[int], num_steps: int) -> np.ndarray:
        """Stacked per-seed noise, float32 (len(seeds), n_noise, horizon, action_dim)."""
        b = self.bundle
        return np.stack(
            [
                sampler.draw_noise(s, b.horizon, b.action_dim, num_steps, b.num_train_timesteps, self.student)
                for s in seeds
            ]
        )

    def encode(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        missing = set(self._dtypes) - set(obs)
        if missing:
            raise ValueError(f"observation keys missing: {sorted(missing)}")
        feeds = {k: np.ascontiguousarray(obs[k], dtype=dt) for k, dt in self._dtypes.items()}
        return self._run_encoder(feeds)

    def _run_encoder(self, feeds: dict[str, np.ndarray]) -> np.ndarray:
        return self._enc.run(["global_cond"], feeds)[0]

    def _run_eps(self, x: np.ndarray, t: np.ndarray, cond: np.ndarray) -> np.ndarray:
        return self._eps.run(["eps"], {"sample": x, "timestep": t, "global_cond": cond})[0]

    def reference(self, obs: Mapping[str, np.ndarray]) -> np.ndarray | float:
        """What the chunk rows are relative to, (B, 1, action_dim) from the newest observation, or 0 for a bundle
        whose chunks are absolute."""
        if self.action_reference is None:
            return 0.0
        ref = np.asarray(obs[self.action_reference], dtype=np.float32)
        return ref.reshape(*ref.shape[:2], -1)[:, -1:, : self.bundle.action_dim]

    def inpainting(
        self, prefixes: list[np.ndarray | None], reference: np.ndarray | float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """(known, mask) for :func:`server.sampler.sample` from per-row prefixes (d, action_dim) in env units
        (None or d = 0: nothing fixed) and :meth:`reference`: known float32 (B, H, A) normalised, mask bool
        (B, H, 1)."""
        b = self.bundle
        known = np.zeros((len(prefixes), b.horizon, b.action_dim), np.float32)
        mask = np.zeros((len(prefixes), b.horizon, 1), bool)
        ref = np.broadcast_to(np.asarray(reference, np.float32), (len(prefixes), 1, b.action_dim))
        for i, p in enumerate(prefixes):
            if p is not None and len(p):
                rows = prefix_rows(b.n_obs_steps, len(p))
                known[i, rows] = (p - ref[i]) * self.scale[rows] + self.offset[rows]
                mask[i, rows] = True
        return known, mask

    def predict(
        self,
        obs: Mapping[str, np.ndarray],
        noise: np.ndarray,
        num_steps: int,
        prefixes: list[np.ndarray | None] | None = None,
        *,
        normalized: bool = False,
    ) -> np.ndarray:
        """``prefixes``: per batch row, None or the (d, action_dim) actions its chunk must start with (env
        units); those rows of the answer are the prefix exactly, the rest are sampled around it.
        ``normalized``: return the sampler's output in the network's units (the action normaliser's [-1, 1]),
        as training's ``predict_action(normalized=True)`` does, instead of the robot's units."""
        cond = self.encode(obs)
        noise = np.asarray(noise, dtype=np.float32)
        if noise.shape[0] != cond.shape[0] or noise.shape[2:] != (self.bundle.horizon, self.bundle.action_dim):
            raise ValueError(
                f"noise shape {noise.shape} does not fit batch {cond.shape[0]}, horizon {self.bundle.horizon}, "
                f"action_dim {self.bundle.action_dim}"
            )

        def eps_fn(x: np.ndarray, t: np.ndarray) -> np.ndarray:
            return self._run_eps(x, t, cond)

        reference = self.reference(obs)
        known, mask = self.inpainting(prefixes, reference) if prefixes is not None else (None, None)
        x = sampler.sample(
            eps_fn, noise, num_steps, self.ac, self.clip_sample, self.clip_range, known, mask, self.student
        )
        if normalized:
            return x
        actions = ((x - self.offset) / self.scale + reference).astype(np.float32, copy=False)
        for i, p in enumerate(prefixes or ()):
            if p is not None and len(p):  # exactly the robot's values, not their normalised round trip
                actions[i, prefix_rows(self.bundle.n_obs_steps, len(p))] = p
        return actions


class OpenVinoPolicy(OrtPolicy):
    """The same policy on OpenVINO's CPU plugin (``pip install 'dpag[openvino]'``, ``DPAG_RUNTIME=openvino``).

    ``inference_precision``: None keeps fp32 (asked for explicitly: on a CPU with AMX or AVX512-BF16 the CPU
    plugin's own default is bfloat16); "bf16" opts in to bfloat16 there, with its own tolerance. One thread at a
    time calls it (the batcher's, or the event loop's for a lone request), so one infer request per graph is
    enough."""

    def __init__(
        self,
        bundle: Bundle | os.PathLike | str,
        *,
        intra_op_threads: int | None = None,
        inference_precision: str | None = None,
    ):
        try:
            import openvino as ov
        except ImportError as e:
            raise BundleError("DPAG_RUNTIME=openvino needs OpenVINO: pip install 'dpag[openvino]'") from e
        self.bundle = bundle if isinstance(bundle, Bundle) else read_bundle(bundle)
        b = self.bundle
        config = {
            "INFERENCE_NUM_THREADS": int(intra_op_threads or default_intra_op_threads()),
            "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": inference_precision or "f32",
        }
        try:
            core = ov.Core()
            self._enc = core.compile_model(str(b.path / OBS_ENCODER), "CPU", config).create_infer_request()
            self._eps = core.compile_model(str(b.path / NOISE_PRED), "CPU", config).create_infer_request()
        except Exception as e:  # OpenVINO raises its own exception types for bad graphs
            raise BundleError(f"{b.path}: OpenVINO cannot load the graphs: {e}") from None
        self._init_sampling()

    def _run_encoder(self, feeds: dict[str, np.ndarray]) -> np.ndarray:
        return np.array(self._enc.infer(feeds)["global_cond"], dtype=np.float32)

    def _run_eps(self, x: np.ndarray, t: np.ndarray, cond: np.ndarray) -> np.ndarray:
        return np.array(self._eps.infer({"sample": x, "timestep": t, "global_cond": cond})["eps"], dtype=np.float32)


def cuda_refusal() -> str | None:
    """Why ``DPAG_RUNTIME=cuda`` cannot run here, in one line; None when onnxruntime has its CUDA provider."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    if "CUDAExecutionProvider" in available:
        return None
    return (
        f"DPAG_RUNTIME=cuda needs onnxruntime's CUDA execution provider, and this onnxruntime {ort.__version__} has "
        f"only {', '.join(available)}: install onnxruntime-gpu in place of onnxruntime (pip uninstall onnxruntime; "
        "pip install 'dpag[cuda]') on a machine with an NVIDIA GPU, or use DPAG_RUNTIME=onnxruntime"
    )


def make_policy(
    bundle: Bundle,
    runtime: str = "onnxruntime",
    *,
    intra_op_threads: int | None = None,
    inter_op_threads: int = 1,
    inference_precision: str | None = None,
) -> OrtPolicy:
    """The runnable policy of a bundle on the chosen runtime (``DPAG_RUNTIME``)."""
    if runtime == "openvino":
        return OpenVinoPolicy(bundle, intra_op_threads=intra_op_threads, inference_precision=inference_precision)
    if runtime not in ("onnxruntime", "cuda"):
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    return OrtPolicy(
        bundle, intra_op_threads=intra_op_threads, inter_op_threads=inter_op_threads, cuda=runtime == "cuda"
    )


def open_policy(bundle: Bundle | os.PathLike | str, runtime: str = "onnxruntime", **kw: Any) -> OrtPolicy:
    """A verified bundle made runnable (:func:`make_policy`): the one door through which code outside the server
    (``training/export.py``'s parity check) runs a bundle as the server does."""
    return make_policy(bundle if isinstance(bundle, Bundle) else read_bundle(bundle), runtime, **kw)
