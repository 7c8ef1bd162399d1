"""Export a training run to a model bundle (DESIGN.md §3) served by `uvicorn server.app:app`.

    python -m training.export RUN_DIR --out MODELS_DIR/NAME/VERSION [--checkpoint PATH] [--default-steps N]

The EMA weights become two ONNX graphs with a dynamic batch axis: `obs_encoder.onnx` (raw observations ->
global condition; normalisation and centre crop inside) and `noise_pred.onnx` (the ConditionalUnet1D).

`noise_pred.onnx` is the same function as `ConditionalUnet1D.forward` written channel-last so that batching
pays on onnxruntime's CPU provider: its Conv kernel (MLAS) runs one im2col + GEMM per sample, with the
output channels as rows and the 16/8/4 positions as columns, so the weights are streamed once per sample
and a batch of 8 costs about 8 single calls.  Here every Conv1d / ConvTranspose1d is one MatMul of
(B * L, k * C_in) gathered windows by a (k * C_in, C_out) weight (the batch folded into the GEMM rows),
GroupNorm is a LayerNormalization over (L, C / groups), Mish is x * n / (n + 2) with n = e^x (e^x + 2)
(ONNX's Softplus kernel is scalar), and the FiLM linears of all residual blocks are one GEMM.
Before anything is written to OUT, the chunk sampled by onnxruntime (server.bundle.open_policy, the server's
runtime) and by PyTorch from the same observations and the same noise must agree within --tolerance (max abs,
normalised units) for batch 1 and 4, DDPM and DDIM; otherwise export fails and says by how much.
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

import numpy as np
import torch
import torch.nn.functional as F

from server import bundle as bundle_lib
from training.config import PolicyConfig
from training.model import DiffusionPolicy

OPSET = 17


class _Encoder(torch.nn.Module):
    def __init__(self, policy: DiffusionPolicy, keys: list[str]):
        super().__init__()
        self.policy, self.keys = policy, keys

    def forward(self, *obs):
        return self.policy.global_cond(dict(zip(self.keys, obs)))


def _mish(x: torch.Tensor) -> torch.Tensor:
    """x * tanh(softplus(x)) from one Exp: tanh(log(1 + e)) = n / (n + 2), n = e (e + 2); exact to float32
    rounding, and e^20 already makes n / (n + 2) round to 1, so clamping there avoids inf / inf."""
    e = torch.exp(torch.clamp(x, max=20.0))
    n = e * (e + 2.0)
    return x * (n / (n + 2.0))


class _Conv(torch.nn.Module):
    """Conv1d on channel-last (B, L, C_in): gather the k-tap windows -> (B, L_out, k * C_in) @ (k * C_in, C_out)."""

    def __init__(self, conv: torch.nn.Conv1d, length: int):
        super().__init__()
        cout, cin, k = conv.weight.shape
        (stride,), (pad,), (dil,) = conv.stride, conv.padding, conv.dilation
        if conv.groups != 1 or dil != 1 or conv.bias is None:
            raise ValueError(f"channel-last export handles Conv1d with bias, groups=1, dilation=1, not {conv}")
        self.k, self.pad, self.pointwise = k, pad, k == 1 and pad == 0 and stride == 1
        self.lout = (length + 2 * pad - k) // stride + 1
        self.register_buffer("w", conv.weight.detach().permute(2, 1, 0).reshape(k * cin, cout).contiguous())
        self.register_buffer("b", conv.bias.detach().clone())
        self.register_buffer("taps", torch.arange(self.lout)[:, None] * stride + torch.arange(k)[None, :])

    def forward(self, x):
        if self.pointwise:
            return torch.matmul(x, self.w) + self.b
        windows = F.pad(x, (0, 0, self.pad, self.pad))[:, self.taps].reshape(-1, self.lout, self.w.shape[0])
        return torch.matmul(windows, self.w) + self.b


class _ConvTranspose(torch.nn.Module):
    """ConvTranspose1d(C, C', 4, stride 2, padding 1) on channel-last (B, L, C) -> (B, 2L, C'):
    out[2m] = x[m-1] W[..., 3] + x[m] W[..., 1] and out[2m+1] = x[m] W[..., 2] + x[m+1] W[..., 0], as one MatMul
    of the windows (x[m-1], x[m], x[m+1]) by a (3C, 2C') weight."""

    def __init__(self, conv: torch.nn.ConvTranspose1d, length: int):
        super().__init__()
        w = conv.weight.detach()  # (C_in, C_out, k)
        cin, cout, k = w.shape
        if (k, conv.stride[0], conv.padding[0], conv.output_padding[0], conv.groups) != (4, 2, 1, 0, 1):
            raise ValueError(f"channel-last export handles ConvTranspose1d(k=4, stride=2, padding=1), not {conv}")
        zero = torch.zeros(cin, cout)
        even = torch.cat([w[:, :, 3], w[:, :, 1], zero])
        odd = torch.cat([zero, w[:, :, 2], w[:, :, 0]])
        self.register_buffer("w", torch.cat([even, odd], dim=1).contiguous())
        self.register_buffer("b", conv.bias.detach().repeat(2))
        self.length, self.cout = length, cout

    def forward(self, x):
        n = self.length
        xp = F.pad(x, (0, 0, 1, 1))
        windows = torch.cat([xp[:, 0:n], xp[:, 1 : n + 1], xp[:, 2 : n + 2]], dim=-1)
        return (torch.matmul(windows, self.w) + self.b).reshape(-1, 2 * n, self.cout)


class _GroupNorm(torch.nn.Module):
    """GroupNorm on channel-last (B, L, C): LayerNormalization of (B, G, L, C / G), then the per-channel affine."""

    def __init__(self, gn: torch.nn.GroupNorm, length: int):
        super().__init__()
        self.groups, self.channels, self.length, self.eps = gn.num_groups, gn.num_channels, length, gn.eps
        self.register_buffer("w", gn.weight.detach().clone())
        self.register_buffer("b", gn.bias.detach().clone())

    def forward(self, x):
        per_group = self.channels // self.groups
        y = x.reshape(-1, self.length, self.groups, per_group).transpose(1, 2)
        y = F.layer_norm(y, (self.length, per_group), eps=self.eps)
        return y.transpose(1, 2).reshape(-1, self.length, self.channels) * self.w + self.b


class _ConvBlock(torch.nn.Module):
    """Conv1dBlock: conv, GroupNorm, Mish."""

    def __init__(self, block: torch.nn.Sequential, length: int):
        super().__init__()
        self.conv, self.norm = _Conv(block[0], length), _GroupNorm(block[1], length)

    def forward(self, x):
        return _mish(self.norm(self.conv(x)))


class _ResBlock(torch.nn.Module):
    """ConditionalResidualBlock1D with its FiLM (scale, bias) computed outside, in the shared FiLM GEMM."""

    def __init__(self, res: torch.nn.Module, length: int):
        super().__init__()
        self.block1, self.block2 = _ConvBlock(res.block1, length), _ConvBlock(res.block2, length)
        self.residual = _Conv(res.residual, length) if isinstance(res.residual, torch.nn.Conv1d) else None
        self.cout = res.cout

    def forward(self, x, film):
        y = self.block1(x) * film[:, None, : self.cout] + film[:, None, self.cout :]
        return self.block2(y) + (x if self.residual is None else self.residual(x))


class _NoisePred(torch.nn.Module):
    """policy.unet (ConditionalUnet1D) as a channel-last graph of MatMuls; same inputs, outputs and function."""

    def __init__(self, policy: DiffusionPolicy):
        super().__init__()
        unet, n = policy.unet, policy.cfg.horizon
        self.step_encoder = unet.step_encoder
        films = []
        self.down = torch.nn.ModuleList()
        for res1, res2, downsample in unet.down:
            films += [res1.film[1], res2.film[1]]
            level = [_ResBlock(res1, n), _ResBlock(res2, n)]
            if isinstance(downsample, torch.nn.Conv1d):
                level.append(_Conv(downsample, n))
                n = level[-1].lout
            self.down.append(torch.nn.ModuleList(level))
        self.mid = torch.nn.ModuleList()
        for res in unet.mid:
            films.append(res.film[1])
            self.mid.append(_ResBlock(res, n))
        self.up = torch.nn.ModuleList()
        for res1, res2, upsample in unet.up:
            films += [res1.film[1], res2.film[1]]
            self.up.append(torch.nn.ModuleList([_ResBlock(res1, n), _ResBlock(res2, n), _ConvTranspose(upsample, n)]))
            n *= 2
        self.final_block, self.final_conv = _ConvBlock(unet.final[0], n), _Conv(unet.final[1], n)
        # every residual block's FiLM is Linear(Mish(cond)): one GEMM for all of them, split in forward order
        self.register_buffer("film_w", torch.cat([f.weight.detach() for f in films]).t().contiguous())
        self.register_buffer("film_b", torch.cat([f.bias.detach() for f in films]))
        self.film_sizes = [f.out_features for f in films]
        self.eps_scale = float(policy.cfg.sample_eps_scale)  # baked in: the server's sampler stays the plain one

    def forward(self, sample, timestep, global_cond):
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        films = iter(torch.split(torch.matmul(_mish(cond), self.film_w) + self.film_b, self.film_sizes, dim=-1))
        x, skips = sample, []  # (B, horizon, action_dim) is already channel-last
        for level in self.down:
            x = level[1](level[0](x, next(films)), next(films))
            skips.append(x)
            if len(level) == 3:
                x = level[2](x)
        for res in self.mid:
            x = res(x, next(films))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=-1)
            x = upsample(res2(res1(x, next(films)), next(films)))
        eps = self.final_conv(self.final_block(x))
        return eps if self.eps_scale == 1.0 else eps * self.eps_scale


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
            _Encoder(policy, keys),
            tuple(obs[k] for k in keys),
            str(out / bundle_lib.OBS_ENCODER),
            input_names=keys,
            output_names=["global_cond"],
            opset_version=OPSET,
            dynamo=False,
            dynamic_axes={**{k: batch for k in keys}, "global_cond": batch},
        )
        torch.onnx.export(
            _NoisePred(policy),
            (sample, timestep, cond),
            str(out / bundle_lib.NOISE_PRED),
            input_names=["sample", "timestep", "global_cond"],
            output_names=["eps"],
            opset_version=OPSET,
            dynamo=False,
            dynamic_axes={"sample": batch, "timestep": batch, "global_cond": batch, "eps": batch},
        )


def parity(policy: DiffusionPolicy, ort_policy, steps: list[int]) -> list[dict]:
    """Max abs difference (normalised units) between torch and onnxruntime chunks, per (batch, steps)."""
    cfg = policy.cfg
    scale = policy.action_normalizer.action_scale.numpy()
    offset = policy.action_normalizer.action_offset.numpy()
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
            got = ort_policy.predict(obs, noise, n) * scale + offset
            rows.append(
                {
                    "batch": batch,
                    "steps": n,
                    "sampler": "DDPM" if n == cfg.num_train_timesteps else "DDIM",
                    "max_abs_diff": float(np.abs(got - ref).max()),
                }
            )
    return rows


def bundle_meta(
    policy: DiffusionPolicy, config: dict, run_dir: Path, name: str, version: str, default_steps: int
) -> dict:
    cfg = policy.cfg
    final = {}
    metrics = run_dir / "metrics.csv"
    if metrics.exists():
        rows = list(csv.DictReader(open(metrics)))
        if rows:
            final = {k: float(v) for k, v in rows[-1].items() if k.startswith(("loss", "val")) and v not in ("", "nan")}
    epochs = int(rows[-1]["epoch"]) + 1 if metrics.exists() and rows else 0
    return {
        "format_version": bundle_lib.FORMAT_VERSION,
        "name": name,
        "version": version,
        "algo": cfg.algo,
        "obs_spec": cfg.obs_spec,
        "action_dim": cfg.action_dim,
        "horizon": cfg.horizon,
        "n_obs_steps": cfg.n_obs_steps,
        "n_action_steps": cfg.n_action_steps,
        "scheduler": {
            "type": "ddpm",
            "num_train_timesteps": cfg.num_train_timesteps,
            "beta_schedule": cfg.beta_schedule,
            "prediction_type": "epsilon",
            "clip_sample": True,
            "clip_sample_range": cfg.clip_sample_range,
        },
        "inference": {"default_steps": default_steps, "max_steps": cfg.num_train_timesteps},
        "normalizer": policy.normalizer_stats(),
        "training": {
            "task": config["train"].get("extra", {}).get("task", ""),
            "dart_std": config["train"].get("extra", {}).get("dart_std", 0.0),
            "preset": cfg.preset,
            "episodes": config["data"]["episodes"],
            "epochs": epochs,
            "final_losses": final,
            "parameters": sum(p.numel() for p in policy.parameters()),
        },
    }


def export(
    run_dir: Path,
    out: Path,
    checkpoint: Path | None = None,
    default_steps: int | None = None,
    tolerance: float = 1e-4,
    sample_eps_scale: float | None = None,
) -> list[dict]:
    policy, config = load_policy(run_dir, checkpoint, sample_eps_scale)
    cfg = policy.cfg
    default_steps = default_steps or cfg.num_inference_steps
    ddim = default_steps if default_steps < cfg.num_train_timesteps else 10
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=out.parent if out.parent.exists() else None))
    try:
        export_onnx(policy, staging)
        files = {f.name: f for f in staging.iterdir()}
        meta = bundle_meta(policy, config, run_dir, out.parent.name or "model", out.name, default_steps)
        bundle_lib.write_bundle(staging, meta, files)
        rows = parity(policy, bundle_lib.open_policy(staging, intra_op_threads=1), [cfg.num_train_timesteps, ddim])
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
        staging.rename(out)
        out.chmod(0o755)
        bundle_lib.read_bundle(out)
        return rows
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def main(argv=None) -> int:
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
    a = p.parse_args(argv)
    rows = export(a.run_dir, a.out, a.checkpoint, a.default_steps, a.tolerance, a.sample_eps_scale)
    print(f"{'batch':>5} {'sampler':>8} {'steps':>5} {'max |ort - torch|':>18}")
    for r in rows:
        print(f"{r['batch']:>5} {r['sampler']:>8} {r['steps']:>5} {r['max_abs_diff']:>18.2e}")
    print(f"bundle written to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
