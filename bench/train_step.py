"""Median training-step time of DP-AG over DP, measured side by side (interleaved) in one run.

    python bench/train_step.py [--steps 20] [--threads N]

Two configurations: the low-dim default (candy_push-like keys, batch 256, U-Net (64, 128, 256)) and an image
configuration (one 96x96 camera cropped to 84x84 + agent_pos, ResNet-18-GN encoder, batch 64). The paper
reports a 4.6% per-epoch overhead on Push-T images (RTX 4090). Prints, never asserts.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from training.config import PolicyConfig
from training.model import DiffusionPolicy

CONFIGS = {
    "low-dim (batch 256)": (
        {"agent_pos": {"shape": [3], "dtype": "float32", "image": False},
         "candies": {"shape": [6], "dtype": "float32", "image": False}}, 256),
    "image 96x96 (batch 64)": (
        {"agent_pos": {"shape": [3], "dtype": "float32", "image": False},
         "scene_image": {"shape": [96, 96, 3], "dtype": "uint8", "image": True}}, 64),
}


def make_batch(spec: dict, batch: int, cfg: PolicyConfig) -> dict:
    obs = {}
    for k, s in spec.items():
        shape = (batch, cfg.n_obs_steps, *s["shape"])
        obs[k] = torch.randint(0, 256, shape, dtype=torch.uint8) if s["image"] else torch.randn(shape)
    return {"obs": obs, "action": torch.randn(batch, cfg.horizon, 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=20, help="timed steps per algorithm and configuration")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--only", choices=list(CONFIGS), default=None)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} threads, {a.steps} timed steps each (interleaved DP / DP-AG)")
    rows = []
    for name, (spec, batch) in CONFIGS.items():
        if a.only and name != a.only:
            continue
        models, opts = {}, {}
        for algo in ("dp", "dpag"):
            torch.manual_seed(0)
            cfg = PolicyConfig(obs_spec=spec, action_dim=2, algo=algo)
            models[algo] = DiffusionPolicy(cfg).train()
            opts[algo] = torch.optim.AdamW(models[algo].parameters(), lr=1e-4)
        data = make_batch(spec, batch, models["dp"].cfg)
        times = {"dp": [], "dpag": []}
        for i in range(a.warmup + a.steps):
            for algo in ("dp", "dpag"):
                t0 = time.perf_counter()
                loss, _ = models[algo](data)
                opts[algo].zero_grad(set_to_none=True)
                loss.backward()
                opts[algo].step()
                if i >= a.warmup:
                    times[algo].append(time.perf_counter() - t0)
        dp, ag = statistics.median(times["dp"]), statistics.median(times["dpag"])
        rows.append((name, dp * 1e3, ag * 1e3, ag / dp))
    print(f"\n{'configuration':<24} {'DP ms/step':>11} {'DP-AG ms/step':>14} {'DP-AG / DP':>11}")
    for name, dp, ag, r in rows:
        print(f"{name:<24} {dp:>11.1f} {ag:>14.1f} {r:>10.2f}x")


if __name__ == "__main__":
    main()
