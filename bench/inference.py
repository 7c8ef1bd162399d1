"""Per action chunk: PyTorch eager vs our onnxruntime bundle vs the compute floor (prints, no asserts).

    python -m bench.inference [--threads 1] [--reps 3] [--cell-seconds 15] [--models small,dp]
                              [--batches 1,8] [--steps 100,10,16] [--paths torch,ort,ort-conv1d,ort-fused]

In one run, for the small U-Net (down_dims 64,128,256) and Diffusion Policy's 64 M-parameter U-Net
(256,512,1024), both with random weights, a limits normaliser of random data and low-dim candy_push-like
observations ({"agent_pos": [3], "candies": [6]}, horizon 16, n_obs_steps 2, action_dim 2):
* each model is saved as a training run (config.json + checkpoints/latest.pt) and exported with
  training.export.export, parity check included (its max |ort - torch| is printed);
* one action chunk per request (observation encoder + the whole denoising loop, DDPM-100 and DDIM-10/16)
  at batch 1 and 8 is timed on three paths with the same intra-op thread count:
    torch       PyTorch eager, DiffusionPolicy.predict_action (how Diffusion Policy and LeRobot run it);
    ort         our bundle, server.runtime.OrtPolicy.predict (channel-last MatMul noise_pred.onnx);
    ort-conv1d  the same OrtPolicy over the plain TorchScript export of ConditionalUnet1D (Conv1d, opset 17),
                i.e. the graph the exporter wrote before, kept here to show what the channel-last graph buys;
    ort-fused   the bundle's encoder, then the whole DDIM loop unrolled into one graph (`FusedDDIM`): one
                onnxruntime call per chunk instead of one per step (DDIM only);
* the compute floor: FLOPs per chunk (torch.utils.flop_counter on the encoder and one U-Net call, times the
  steps) divided by the float32 GEMM rate measured here (torch matmul 2048^2, best of the start and the end
  of the run), and each path's ratio to it.  At batch 1 the big U-Net is bound by streaming its weights
  from memory instead, so the weight-streaming time per chunk (U-Net bytes x steps / measured read
  bandwidth, "DRAM weights") is printed too; it is no floor for a U-Net that fits in the caches.
Every timing is the median of --reps repetitions after one warm-up; a cell stops early (at least one
repetition) once it has used --cell-seconds, and is then marked with '*'.  DDPM-100 of the big U-Net at
batch 8 in PyTorch eager takes tens of seconds per chunk on 2 cores, so it usually gets one repetition.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from torch.utils.flop_counter import FlopCounterMode

from server import bundle as bundle_lib
from server.runtime import OrtPolicy
from server.sampler import draw_noise, timesteps
from training import export as export_lib
from training.config import PolicyConfig
from training.model import DiffusionPolicy, limits_stats
from training.onnx_graphs import NoisePredGraph

OBS_SPEC = {
    "agent_pos": {"shape": [3], "dtype": "float32", "image": False},
    "candies": {"shape": [6], "dtype": "float32", "image": False},
}
MODELS = {"small": (64, 128, 256), "dp": (256, 512, 1024)}
PATHS = {"torch": "PyTorch eager", "ort": "ORT bundle", "ort-conv1d": "ORT Conv1d graph", "ort-fused": "ORT fused loop"}


class FusedDDIM(torch.nn.Module):
    """The whole DDIM-n loop of `server.sampler.sample` (no inpainting) unrolled into one graph around the bundle's
    channel-last U-Net: (global_cond, x_T) -> normalised x_0, so a chunk costs one onnxruntime call per sampler
    instead of one per step. DDPM's n = K is left out: it would hold K copies of the U-Net's nodes."""

    def __init__(self, policy: DiffusionPolicy, num_steps: int):
        super().__init__()
        self.net = NoisePredGraph(policy)
        ac, clip = policy.alphas_cumprod.double().numpy(), policy.cfg.clip_sample_range
        step = policy.cfg.num_train_timesteps // num_steps
        visited = timesteps(num_steps, len(ac))
        self.plan = [(t, float(ac[t]), float(ac[t - step]) if t >= step else 1.0) for t in visited]
        self.clip = float(clip)

    def forward(self, global_cond: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        ones = torch.ones_like(x[:, 0, 0], dtype=torch.long)
        for t, a_t, a_prev in self.plan:
            eps = self.net(x, ones * t, global_cond)
            x0 = ((x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)).clamp(-self.clip, self.clip)
            eps = (x - math.sqrt(a_t) * x0) / math.sqrt(1 - a_t)
            x = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps
        return x


class FusedRunner:
    """`OrtPolicy.predict` for DDIM with the loop in one call: the bundle's encoder, then one fused graph per step
    count (exported on first use)."""

    def __init__(self, policy: DiffusionPolicy, bundle: bundle_lib.Bundle, out: Path, threads: int):
        self.policy, self.out, self.threads = policy, out, threads
        self.ort = OrtPolicy(bundle, intra_op_threads=threads)
        self.sessions: dict[int, ort.InferenceSession] = {}
        out.mkdir(parents=True, exist_ok=True)

    def session(self, n: int) -> ort.InferenceSession:
        if n not in self.sessions:
            cfg = self.policy.cfg
            example = export_lib.example_obs(self.policy, 2, 0)
            cond = self.policy.global_cond({k: torch.from_numpy(v) for k, v in example.items()})
            path = self.out / f"fused_ddim{n}.onnx"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    FusedDDIM(self.policy, n).eval(),
                    (cond, torch.zeros(2, cfg.horizon, cfg.action_dim)),
                    str(path),
                    input_names=["global_cond", "x"],
                    output_names=["x0"],
                    opset_version=export_lib.OPSET,
                    dynamo=False,
                    dynamic_axes={k: {0: "batch"} for k in ("global_cond", "x", "x0")},
                )
            so = ort.SessionOptions()
            so.intra_op_num_threads, so.inter_op_num_threads = self.threads, 1
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            self.sessions[n] = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
        return self.sessions[n]

    def predict(self, obs: dict, noise: np.ndarray, n: int) -> np.ndarray:
        if n == self.policy.cfg.num_train_timesteps:
            raise ValueError("the fused path runs DDIM only")
        x = self.session(n).run(["x0"], {"global_cond": self.ort.encode(obs), "x": noise[:, 0]})[0]
        return ((x - self.ort.offset) / self.ort.scale).astype(np.float32, copy=False)


def make_run(run_dir: Path, down_dims: tuple[int, ...], seed: int = 0) -> None:
    """A run dir as training/train.py leaves it: random weights, a limits normaliser of random data."""
    torch.manual_seed(seed)
    cfg = PolicyConfig(obs_spec=OBS_SPEC, action_dim=2, horizon=16, n_obs_steps=2, down_dims=down_dims, algo="dp")
    policy = DiffusionPolicy(cfg)
    rng = np.random.default_rng(seed)
    stats = {"action": limits_stats(rng.uniform(-0.3, 0.3, (1000, 2)))}
    for k, s in OBS_SPEC.items():
        stats[k] = limits_stats(rng.uniform(-0.5, 0.5, (1000, *s["shape"])))
    policy.set_normalizer(stats)
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "config.json").write_text(
        json.dumps({"policy": dataclasses.asdict(cfg), "train": {"extra": {"task": "bench"}}, "data": {"episodes": 0}})
    )
    torch.save({"ema": {"model": policy.state_dict(), "step": 0}}, run_dir / "checkpoints" / "latest.pt")


def conv1d_bundle(policy: DiffusionPolicy, bundle: bundle_lib.Bundle, out: Path) -> Path:
    """A copy of `bundle` whose noise_pred.onnx is the plain TorchScript export of policy.unet (Conv1d, NCL)."""
    out.mkdir(parents=True)
    cfg = policy.cfg
    cond_dim = policy.unet.down[0][0].film[1].in_features - cfg.diffusion_step_embed_dim
    args = (torch.zeros(2, cfg.horizon, cfg.action_dim), torch.zeros(2, dtype=torch.long), torch.zeros(2, cond_dim))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            policy.unet,
            args,
            str(out / "plain.onnx"),
            input_names=["sample", "timestep", "global_cond"],
            output_names=["eps"],
            opset_version=export_lib.OPSET,
            dynamo=False,
            dynamic_axes={k: {0: "batch"} for k in ("sample", "timestep", "global_cond", "eps")},
        )
    files = {bundle_lib.OBS_ENCODER: bundle.path / bundle_lib.OBS_ENCODER, bundle_lib.NOISE_PRED: out / "plain.onnx"}
    dst = out / "bundle"
    bundle_lib.write_bundle(dst, {k: v for k, v in bundle.meta.items() if k != "files"}, files)
    return dst


def gemm_gflops(threads: int, n: int = 2048, reps: int = 5) -> float:
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = min(_time(lambda: a @ b) for _ in range(reps))
    return 2 * n**3 / best / 1e9


def read_gbps(threads: int, mb: int = 512, reps: int = 5) -> float:
    torch.set_num_threads(threads)
    x = torch.rand(mb * (1 << 20) // 4)
    x.sum()
    best = min(_time(lambda: x.sum()) for _ in range(reps))
    return x.numel() * 4 / best / 1e9


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def flops(policy: DiffusionPolicy, obs: dict, batch: int) -> tuple[int, int]:
    """(encoder FLOPs, U-Net FLOPs per call) at this batch."""
    cfg = policy.cfg
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            cond = policy.global_cond(obs)
        enc = fc.get_total_flops()
        with FlopCounterMode(display=False) as fc:
            policy.unet(torch.zeros(batch, cfg.horizon, cfg.action_dim), torch.full((batch,), 50), cond)
    return enc, fc.get_total_flops()


def timed(fn, warmup, reps: int, budget: float) -> tuple[float, int, bool]:
    """Median seconds of fn() over up to reps repetitions (at least one) within budget seconds; capped flag."""
    warmup()
    times, t0 = [], time.perf_counter()
    while len(times) < reps:
        times.append(_time(fn))
        if time.perf_counter() - t0 + times[-1] > budget:
            break
    return float(np.median(times)), len(times), len(times) < reps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.inference", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch.set_num_threads and ORT intra-op threads, equal for both (default 1: the server's "
        "default on 2 cores; on a shared machine 2 OpenMP threads spin-wait for each other)",
    )
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--cell-seconds", type=float, default=15.0, help="time budget of one table cell")
    p.add_argument("--models", default="small,dp", help=f"comma list of {sorted(MODELS)}")
    p.add_argument("--batches", default="1,8")
    p.add_argument("--steps", default="100,10,16", help="100 = DDPM (num_train_timesteps), fewer = DDIM")
    p.add_argument("--paths", default=",".join(PATHS), help=f"comma list of {list(PATHS)}")
    a = p.parse_args(argv)
    models = a.models.split(",")
    paths = a.paths.split(",")
    for m in models:
        if m not in MODELS:
            p.error(f"--models: unknown model {m!r}; choose from {sorted(MODELS)}")
    for q in paths:
        if q not in PATHS:
            p.error(f"--paths: unknown path {q!r}; choose from {list(PATHS)}")
    batches = [int(x) for x in a.batches.split(",")]
    steps = [int(x) for x in a.steps.split(",")]
    threads = a.threads

    cpu = (
        next(
            (ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
            platform.processor(),
        )
        if os.path.exists("/proc/cpuinfo")
        else platform.processor()
    )
    print(
        f"# bench/inference.py  {time.strftime('%Y-%m-%d %H:%M:%S')}  {cpu}, {os.cpu_count()} logical cores, "
        f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    print(
        f"# torch {torch.__version__} (set_num_threads({threads})), onnxruntime {ort.__version__} "
        f"(intra_op_num_threads={threads}, inter_op 1, ORT_ENABLE_ALL), numpy {np.__version__}"
    )
    gemm0, bw = gemm_gflops(threads), read_gbps(threads)
    print(
        f"# float32 GEMM rate (torch 2048^2 matmul, {threads} thread(s)): {gemm0:.1f} GFLOP/s; "
        f"memory read bandwidth (torch sum of 512 MB): {bw:.1f} GB/s",
        flush=True,
    )

    results, info = {}, {}
    fused_diffs: list[float] = []  # max |fused - per-step| chunk, env units, per cell
    with tempfile.TemporaryDirectory(prefix="bench-inference-") as tmp:
        tmp = Path(tmp)
        for m in models:
            run = tmp / "runs" / m
            make_run(run, MODELS[m])
            t0 = time.perf_counter()
            rows = export_lib.export(run, tmp / "models" / m / "1")
            print(
                f"# {m}: exported in {time.perf_counter() - t0:.1f} s, parity max |ort - torch| "
                + ", ".join(f"B{r['batch']} {r['sampler']}-{r['steps']} {r['max_abs_diff']:.1e}" for r in rows),
                flush=True,
            )
            policy = export_lib.load_policy(run)[0]
            bundle = bundle_lib.read_bundle(tmp / "models" / m / "1")
            runners = {}
            if "ort" in paths:
                runners["ort"] = OrtPolicy(bundle, intra_op_threads=threads)
            if "ort-fused" in paths:
                runners["ort-fused"] = FusedRunner(policy, bundle, tmp / "fused" / m, threads)
            if "ort-conv1d" in paths:
                runners["ort-conv1d"] = OrtPolicy(
                    conv1d_bundle(policy, bundle, tmp / "conv1d" / m), intra_op_threads=threads
                )
            unet_params = sum(x.numel() for x in policy.unet.parameters())
            info[m] = {"params": unet_params, "dims": MODELS[m]}
            K = policy.cfg.num_train_timesteps
            for b in batches:
                obs = export_lib.example_obs(policy, b, seed=b)
                obs_t = {k: torch.from_numpy(v) for k, v in obs.items()}
                f_enc, f_unet = flops(policy, obs_t, b)
                for n in steps:
                    noise = np.stack([draw_noise(s, policy.cfg.horizon, policy.cfg.action_dim, n, K) for s in range(b)])
                    warm_noise = noise[:, :1]  # a one-step DDIM call warms the same kernels cheaply
                    key = (m, n, b)
                    results[key] = {"flops": f_enc + n * f_unet, "weight_bytes": n * unet_params * 4}
                    for q in paths:
                        if q == "ort-fused" and n == K:
                            results[key][q] = (float("nan"), 0, False)
                            continue
                        if q == "ort-fused":
                            fused = runners[q].predict(obs, noise, n)
                            per_step = runners["ort"].predict(obs, noise, n) if "ort" in runners else fused
                            fused_diffs.append(float(np.abs(fused - per_step).max()))
                        if q == "torch":
                            torch.set_num_threads(threads)
                            noise_t, warm_t = torch.from_numpy(noise), torch.from_numpy(warm_noise)
                            fn = functools.partial(policy.predict_action, obs_t, noise=noise_t, num_steps=n)
                            warm = functools.partial(policy.predict_action, obs_t, noise=warm_t, num_steps=1)
                        else:
                            r = runners[q]
                            fn = functools.partial(r.predict, obs, noise, n)
                            warm = functools.partial(r.predict, obs, warm_noise, 1 if q != "ort-fused" else n)
                        results[key][q] = timed(fn, warm, a.reps, a.cell_seconds)
                        sec, reps, capped = results[key][q]
                        print(
                            f"#   {m:5s} {_sampler(n, K):8s} B={b}  {q:10s} {sec * 1e3:10.1f} ms  "
                            f"({reps} rep{'s' * (reps > 1)}"
                            f"{', capped' if capped else ''})",
                            flush=True,
                        )
            del runners
    gemm1 = gemm_gflops(threads)
    gemm = max(gemm0, gemm1)
    print(f"# GEMM rate at the end of the run: {gemm1:.1f} GFLOP/s; floor uses the best, {gemm:.1f} GFLOP/s")
    print()
    _table(results, info, models, steps, batches, paths, gemm, bw, threads, K)
    if fused_diffs:
        print(
            f"ORT fused loop: one onnxruntime call per chunk (DDIM unrolled); its chunks differ from the "
            f"per-step path's by at most {max(fused_diffs):.1e} (env units)"
        )
    return 0


def _sampler(n: int, k: int) -> str:
    return f"DDPM-{n}" if n == k else f"DDIM-{n}"


def _table(results, info, models, steps, batches, paths, gemm, bw, threads, K) -> None:
    head = ["U-Net", "sampler", "B", "floor ms", "DRAM weights ms"]
    for q in paths:
        head += [f"{PATHS[q]} ms", "x floor"]
    if len(batches) > 1:
        head += [f"per chunk B{batches[-1]}/B{batches[0]} ({', '.join(paths)})"]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" if i < 2 else "---:" for i in range(len(head))) + "|")
    capped = False
    for m in models:
        for n in steps:
            for b in batches:
                r = results[(m, n, b)]
                floor = r["flops"] / (gemm * 1e9) * 1e3
                row = [
                    f"{'x'.join(str(d) for d in info[m]['dims'])} ({info[m]['params'] / 1e6:.1f} M)",
                    _sampler(n, K),
                    str(b),
                    f"{floor:.2f}",
                    f"{r['weight_bytes'] / (bw * 1e9) * 1e3:.1f}",
                ]
                for q in paths:
                    sec, _, c = r[q]
                    capped |= c
                    row += [f"{sec * 1e3:.1f}{'*' if c else ''}", f"{sec * 1e3 / floor:.1f}"]
                if len(batches) > 1:
                    if b == batches[-1]:
                        base = results[(m, n, batches[0])]
                        row.append(" / ".join(f"{(r[q][0] / b) / (base[q][0] / batches[0]):.2f}" for q in paths))
                    else:
                        row.append("")
                print("| " + " | ".join(row) + " |")
    big = max(v["params"] for v in info.values()) * 4
    print()
    print(
        f"ms = wall time of one call producing B action chunks (observation encoder + the whole denoising loop), "
        f"{threads} intra-op thread(s) on every path. floor = FLOPs per call / {gemm:.0f} GFLOP/s (float32 GEMM "
        f"measured in this run); DRAM weights = U-Net float32 weights x steps / {bw:.1f} GB/s (read bandwidth "
        f"measured in this run): what streaming every weight from memory once per step costs, the real batch-1 "
        f"floor of a U-Net too big for the caches (largest here: {big / 1e6:.0f} MB). Last column: cost "
        f"per chunk at batch {batches[-1]} over batch {batches[0]} (< 1: batching pays)."
    )
    if capped:
        print("* fewer repetitions than --reps: the cell reached --cell-seconds.")


if __name__ == "__main__":
    sys.exit(main())
