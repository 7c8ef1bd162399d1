"""Export a training run to a model bundle (DESIGN.md §3) served by `uvicorn server.app:app`.

    python -m training.export RUN_DIR --out MODELS_DIR/NAME/VERSION [--checkpoint PATH] [--default-steps N]

The EMA weights become two ONNX graphs with a dynamic batch axis: `obs_encoder.onnx` (raw observations ->
global condition; normalisation and centre crop inside) and `noise_pred.onnx` (the ConditionalUnet1D).

`noise_pred.onnx` is `ConditionalUnet1D.forward` written channel-last (`training/onnx_graphs.py` says why and how).
Before anything is written to OUT, the chunk sampled by onnxruntime (server.runtime.open_policy, the server's
runtime) and by PyTorch from the same observations and the same noise must agree within --tolerance (max abs,
normalised units) for batch 1 and 4, DDPM and DDIM (a distilled student: 1 step, its default and its most);
otherwise export fails and says by how much.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from client.protocol import check_n_action_steps
from server import bundle as bundle_lib
from server.runtime import open_policy
from server.sampler import max_steps
from training.config import PolicyConfig
from training.model import DiffusionPolicy
from training.onnx_graphs import NoisePredGraph, ObsEncoderGraph

if TYPE_CHECKING:
    from server.runtime import OrtPolicy

OPSET = 17


def load_policy(
    run_dir: Path, checkpoint: Path | None = None, sample_eps_scale: float | None = None
) -> tuple[DiffusionPolicy, dict]:
    """The EMA policy of a run (eval mode) and the run's config.json; ``sample_eps_scale`` overrides the
    run's (an inference-time setting: the weights do not depend on it)."""
    config = json.loads((run_dir / "config.json").read_text())
    if sample_eps_scale is not None:
        config["policy"]["sample_eps_scale"] = float(sample_eps_scale)
    policy = DiffusionPolicy(PolicyConfig.from_dict(config["policy"]))
    state = torch.load(checkpoint or run_dir / "checkpoints" / "latest.pt", map_location="cpu", weights_only=True)
    policy.load_state_dict(state["ema"]["model"])
    return policy.eval(), config


def example_obs(policy: DiffusionPolicy, batch: int, seed: int) -> dict[str, np.ndarray]:
    """Observations spread over the normaliser's range (low-dim) and random pixels (images)."""
    cfg, rng = policy.cfg, np.random.default_rng(seed)
    obs = {}
    for k, s in cfg.obs_spec.items():
        shape = (batch, cfg.n_obs_steps, *s["shape"])
        if s["image"]:
            obs[k] = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            n = policy.obs_encoder.normalizer
            scale, offset = getattr(n, f"{k}_scale").numpy(), getattr(n, f"{k}_offset").numpy()
            u = rng.uniform(-1, 1, (batch, cfg.n_obs_steps, scale.size))
            obs[k] = ((u - offset) / scale).reshape(shape).astype(np.float32)
    return obs


def export_onnx(policy: DiffusionPolicy, out: Path) -> None:
    cfg = policy.cfg
    keys = list(cfg.obs_spec)
    obs = {k: torch.from_numpy(v) for k, v in example_obs(policy, 2, 0).items()}
    cond = policy.global_cond(obs)
    sample = torch.zeros(2, cfg.horizon, cfg.action_dim)
    timestep = torch.zeros(2, dtype=torch.long)
    batch = {0: "batch"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            ObsEncoderGraph(policy, keys).eval(),  # a fresh module is in training mode, and export restores it
            tuple(obs[k] for k in keys),
            str(out / bundle_lib.OBS_ENCODER),
            input_names=keys,
            output_names=["global_cond"],
            opset_version=OPSET,
            dynamo=False,
            dynamic_axes={**{k: batch for k in keys}, "global_cond": batch},
        )
        torch.onnx.export(
            NoisePredGraph(policy).eval(),
            (sample, timestep, cond),
            str(out / bundle_lib.NOISE_PRED),
            input_names=["sample", "timestep", "global_cond"],
            output_names=["eps"],
            opset_version=OPSET,
            dynamo=False,
            dynamic_axes={"sample": batch, "timestep": batch, "global_cond": batch, "eps": batch},
        )


def parity(policy: DiffusionPolicy, ort_policy: OrtPolicy, steps: list[int]) -> list[dict]:
    """Max abs difference (normalised units) between torch and onnxruntime chunks, per (batch, steps)."""
    cfg = policy.cfg
    rows = []
    for batch in (1, 4):
        obs = example_obs(policy, batch, seed=batch)
        for n in steps:
            noise = ort_policy.noise(list(range(batch)), n)
            ref = policy.predict_action(
                {k: torch.from_numpy(v) for k, v in obs.items()},
                noise=torch.from_numpy(noise),
                num_steps=n,
                normalized=True,
            ).numpy()
            got = ort_policy.predict(obs, noise, n, normalized=True)
            rows.append(
                {
                    "batch": batch,
                    "steps": n,
                    "sampler": sampler_name(cfg, n),
                    "max_abs_diff": float(np.abs(got - ref).max()),
                }
            )
    return rows


def sampler_name(cfg: PolicyConfig, num_steps: int) -> str:
    if cfg.student is not None:
        return bundle_lib.scheduler_type(cfg.student)
    return "DDPM" if num_steps == cfg.num_train_timesteps else "DDIM"


def parity_steps(cfg: PolicyConfig, default_steps: int) -> list[int]:
    """The samplers export checks: DDPM and a DDIM (the default's when it is one), or a student's 1 step, its
    default and its most."""
    if cfg.student is not None:
        return sorted({1, default_steps, len(cfg.student.timesteps)})
    return [cfg.num_train_timesteps, default_steps if default_steps < cfg.num_train_timesteps else 10]


def bundle_meta(
    policy: DiffusionPolicy,
    config: dict,
    run_dir: Path,
    name: str,
    version: str,
    default_steps: int,
    n_action_steps: int | None = None,
) -> bundle_lib.BundleMeta:
    """``n_action_steps``: the rows a controller executes per chunk, when it differs from the run's (a serving
    choice: training only used it to pad the windows at episode ends)."""
    cfg = policy.cfg
    n_action_steps = n_action_steps or cfg.n_action_steps
    try:
        check_n_action_steps(n_action_steps, cfg.horizon, cfg.n_obs_steps, "--n-action-steps")
    except ValueError as e:
        raise SystemExit(str(e)) from None
    final = {}
    metrics = run_dir / "metrics.csv"
    rows = list(csv.DictReader(open(metrics))) if metrics.exists() else []
    if rows:
        final = {k: float(v) for k, v in rows[-1].items() if k.startswith(("loss", "val")) and v not in ("", "nan")}
    extra = config["train"].get("extra", {})
    return bundle_lib.BundleMeta(
        name=name,
        version=version,
        algo=cfg.algo,
        obs_spec={k: bundle_lib.ObsSpec.from_json(s) for k, s in cfg.obs_spec.items()},
        action_dim=cfg.action_dim,
        horizon=cfg.horizon,
        n_obs_steps=cfg.n_obs_steps,
        n_action_steps=n_action_steps,
        num_train_timesteps=cfg.num_train_timesteps,
        clip_sample_range=cfg.clip_sample_range,
        default_steps=default_steps,
        max_steps=max_steps(cfg.num_train_timesteps, cfg.student),
        student=cfg.student,
        normalizer=policy.normalizer_stats(),
        training={
            "task": extra.get("task", ""),
            "dart_std": extra.get("dart_std", 0.0),
            "preset": cfg.preset,
            "episodes": config["data"]["episodes"],
            "epochs": int(rows[-1]["epoch"]) + 1 if rows else 0,
            "final_losses": final,
            "parameters": sum(p.numel() for p in policy.parameters()),
        },
    )


def export(
    run_dir: Path,
    out: Path,
    checkpoint: Path | None = None,
    default_steps: int | None = None,
    tolerance: float = 1e-4,
    sample_eps_scale: float | None = None,
    n_action_steps: int | None = None,
) -> list[dict]:
    policy, config = load_policy(run_dir, checkpoint, sample_eps_scale)
    cfg = policy.cfg
    default_steps = default_steps or cfg.num_inference_steps
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=out.parent if out.parent.exists() else None))
    try:
        export_onnx(policy, staging)
        files = {f.name: f for f in staging.iterdir()}
        meta = bundle_meta(policy, config, run_dir, out.parent.name or "model", out.name, default_steps, n_action_steps)
        bundle_lib.write_bundle(staging, meta, files)
        rows = parity(policy, open_policy(staging, intra_op_threads=1), parity_steps(cfg, default_steps))
        worst = max(r["max_abs_diff"] for r in rows)
        if worst > tolerance:
            detail = ", ".join(f"batch {r['batch']} {r['sampler']}-{r['steps']}: {r['max_abs_diff']:.2e}" for r in rows)
            raise SystemExit(
                f"export parity failed: onnxruntime and PyTorch chunks differ by up to {worst:.3e} "
                f"> {tolerance:g} (normalised units): {detail}. Nothing written to {out}."
            )
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        staging.rename(out)  # the bundle parity just ran is the one served: open_policy verified its hashes
        out.chmod(0o755)
        return rows
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.export", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, required=True, help="MODELS_DIR/NAME/VERSION")
    p.add_argument("--checkpoint", type=Path, default=None, help="default: RUN_DIR/checkpoints/latest.pt")
    p.add_argument(
        "--default-steps",
        type=int,
        default=None,
        help="denoising steps when a request names none (default: the run's num_inference_steps)",
    )
    p.add_argument("--tolerance", type=float, default=1e-4)
    p.add_argument(
        "--sample-eps-scale",
        type=float,
        default=None,
        help="sampler's eps multiplier baked into noise_pred.onnx (default: the run's, normally 1)",
    )
    p.add_argument(
        "--n-action-steps",
        type=int,
        default=None,
        help="chunk rows a controller executes per chunk (default: the run's n_action_steps)",
    )
    a = p.parse_args(argv)
    rows = export(a.run_dir, a.out, a.checkpoint, a.default_steps, a.tolerance, a.sample_eps_scale, a.n_action_steps)
    print(f"{'batch':>5} {'sampler':>8} {'steps':>5} {'max |ort - torch|':>18}")
    for r in rows:
        print(f"{r['batch']:>5} {r['sampler']:>8} {r['steps']:>5} {r['max_abs_diff']:>18.2e}")
    print(f"bundle written to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
