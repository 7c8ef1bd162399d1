"""Training-step time, measured side by side (interleaved) in one run.

    python -m bench.train_step [--steps 20] [--threads N] [--only NAME] [--data X.zarr]
    python -m bench.train_step --only none --image --steps 3 [--image-data X_rgb.zarr]

1. DP-AG over DP (below), for each preset: ``paper`` (double backward through the U-Net: its VJP keeps a
   second-order graph) and ``reference`` (the released code's detached VJP, no second-order graph).
2. ``--data X.zarr``: a whole DP step on real windows of a dataset (sample the batch, forward, backward, optimiser,
   EMA), before and after the throughput work: per-sample collation + a per-parameter EMA loop + foreach AdamW
   (before) against batched window indexing + a foreach EMA + fused AdamW (after), and the recipes' batch sizes
   and U-Net widths in ms/step and samples/s.

3. ``--image``: the image DP step, from Diffusion Policy's encoder at its size (96x96 renders cropped to 84x84,
   full-width ResNet-18, one per camera) to the CPU recipe, one reduction at a time; ``--image-data`` times the
   data path (zarr read, window indexing, crop and normalise) against it.

Two configurations: the low-dim default (candy_push-like keys, batch 256, U-Net (64, 128, 256)) and an image
configuration (one 96x96 camera cropped to 84x84 + agent_pos, ResNet-18-GN encoder, batch 64). The paper
reports a 4.6% per-epoch overhead on Push-T images (RTX 4090). Prints, never asserts.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time

import numpy as np
import torch

from training.config import PolicyConfig
from training.model import EMA, DiffusionPolicy

VARIANTS = {
    "dp": {"algo": "dp"},
    "dpag paper": {"algo": "dpag"},
    "dpag reference": {"algo": "dpag", "preset": "reference"},
}
# the recipes' low-dim model (training/recipes/*.json); the other configurations use PolicyConfig's defaults
CONFIG_MODEL = {"low-dim recipe (batch 64)": {"down_dims": (32, 64, 128)}}
CONFIGS = {
    "low-dim recipe (batch 64)": (
        {
            "agent_pos": {"shape": [3], "dtype": "float32", "image": False},
            "candies": {"shape": [6], "dtype": "float32", "image": False},
        },
        64,
    ),
    "low-dim (batch 256)": (
        {
            "agent_pos": {"shape": [3], "dtype": "float32", "image": False},
            "candies": {"shape": [6], "dtype": "float32", "image": False},
        },
        256,
    ),
    "image 96x96 (batch 64)": (
        {
            "agent_pos": {"shape": [3], "dtype": "float32", "image": False},
            "scene_image": {"shape": [96, 96, 3], "dtype": "uint8", "image": True},
        },
        64,
    ),
}


def make_batch(spec: dict, batch: int, cfg: PolicyConfig) -> dict:
    obs = {}
    for k, s in spec.items():
        shape = (batch, cfg.n_obs_steps, *s["shape"])
        obs[k] = torch.randint(0, 256, shape, dtype=torch.uint8) if s["image"] else torch.randn(shape)
    return {"obs": obs, "action": torch.randn(batch, cfg.horizon, 2)}


def collate_per_sample(dataset, idx) -> dict:
    """The collation training used before batched indexing: one __getitem__ per window, then stack."""
    items = [dataset[int(i)] for i in idx]
    return {
        "obs": {k: torch.stack([it["obs"][k] for it in items]) for k in items[0]["obs"]},
        "action": torch.stack([it["action"] for it in items]),
    }


class LoopEMA(EMA):
    """The EMA update training used before the foreach version: one mul_/add_ per parameter."""

    @torch.no_grad()
    def update(self, model) -> None:
        d = self.decay()
        for ema_p, p in zip(self.model.parameters(), model.parameters()):
            ema_p.mul_(d).add_(p.detach(), alpha=1 - d)
        for ema_b, b in zip(self.model.buffers(), model.buffers()):
            ema_b.copy_(b)
        self.step += 1


def dataset_steps(path: str, steps: int, warmup: int) -> None:
    from training import data as data_lib

    data, ends = data_lib.read_replay_buffer(path)
    spec = data_lib.infer_obs_spec(data)
    ds = data_lib.SequenceDataset(data, ends, np.arange(len(ends)), list(spec), 16, 2, 8)
    variants = {  # name -> (down_dims, batch, before?)
        "before: (64,128,256) b256": ((64, 128, 256), 256, True),
        "after:  (64,128,256) b256": ((64, 128, 256), 256, False),
        "after:  (32,64,128) b256": ((32, 64, 128), 256, False),
        "after:  (32,64,128) b64": ((32, 64, 128), 64, False),
    }
    runs = {}
    for name, (dims, batch, before) in variants.items():
        torch.manual_seed(0)
        pol = DiffusionPolicy(
            PolicyConfig(obs_spec=spec, action_dim=int(data["action"].shape[-1]), algo="dp", down_dims=dims)
        ).train()
        pol.set_normalizer(data_lib.normalizer_stats(data, spec))
        opt = torch.optim.AdamW(pol.parameters(), lr=1e-4, **({} if before else {"fused": True}))
        runs[name] = (pol, opt, (LoopEMA if before else EMA)(pol), batch, before, [])
    rng = np.random.default_rng(0)
    for i in range(warmup + steps):
        for pol, opt, ema, batch, before, times in runs.values():
            idx = rng.integers(0, len(ds), batch)
            t0 = time.perf_counter()
            b = collate_per_sample(ds, idx) if before else ds.batch(idx)
            loss, _ = pol(b)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            ema.update(pol)
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    base = statistics.median(runs["before: (64,128,256) b256"][5])
    print(f"\nwhole DP step on {path} ({len(ds)} windows)")
    print(f"{'variant':<28} {'ms/step':>9} {'samples/s':>10} {'vs before':>10}")
    for name, (_, _, _, batch, _, times) in runs.items():
        m = statistics.median(times)
        print(f"{name:<28} {m * 1e3:>9.1f} {batch / m:>10.0f} {base / m:>9.2f}x")


# the image configuration, reduced one choice at a time (two cameras + ee_pos + ft, DP, the recipes' U-Net, batch 64):
# name -> (render size, PolicyConfig overrides, channels-last); the first is Diffusion Policy's encoder at its size
IMAGE_VARIANTS = {
    "DP encoder: 96px crop 84, width 1, 2 encoders": (96, {"crop_shape": (84, 84)}, False),
    "render 64px, crop 56": (64, {"crop_shape": (56, 56)}, False),
    "+ width 0.5": (64, {"crop_shape": (56, 56), "image_width": 0.5}, False),
    "+ width 0.25": (64, {"crop_shape": (56, 56), "image_width": 0.25}, False),
    "+ width 0.25, channels-last": (64, {"crop_shape": (56, 56), "image_width": 0.25}, True),
    "+ width 0.25, 16 keypoints": (
        64,
        {"crop_shape": (56, 56), "image_width": 0.25, "spatial_softmax_keypoints": 16},
        False,
    ),
    "+ width 0.25, one shared encoder (recipe)": (
        64,
        {"crop_shape": (56, 56), "image_width": 0.25, "share_image_encoder": True},
        False,
    ),
    "96px crop 84, width 0.25, shared": (
        96,
        {"crop_shape": (84, 84), "image_width": 0.25, "share_image_encoder": True},
        False,
    ),
}


def camera_spec(size: int) -> dict:
    return {
        "ee_pos": {"shape": [3], "dtype": "float32", "image": False},
        "ft": {"shape": [6], "dtype": "float32", "image": False},
        "scene_image": {"shape": [size, size, 3], "dtype": "uint8", "image": True},
        "wrist_image": {"shape": [size, size, 3], "dtype": "uint8", "image": True},
    }


def image_steps(steps: int, warmup: int, only: str | None, csv_path: str | None) -> None:
    """Whole DP steps (forward, backward, AdamW) of each image variant, interleaved, at batch 64."""
    runs = {}
    for name, (size, kw, channels_last) in IMAGE_VARIANTS.items():
        if only and only not in name:
            continue
        torch.manual_seed(0)
        cfg = PolicyConfig(obs_spec=camera_spec(size), action_dim=3, algo="dp", down_dims=(32, 64, 128), **kw)
        pol = DiffusionPolicy(cfg).train()
        if channels_last:
            pol = pol.to(memory_format=torch.channels_last)
        batch = make_batch(cfg.obs_spec, 64, cfg)
        batch["action"] = torch.randn(64, cfg.horizon, 3)
        runs[name] = (pol, torch.optim.AdamW(pol.parameters(), lr=1e-4, fused=True), batch, [])
    for i in range(warmup + steps):
        for pol, opt, batch, times in runs.values():
            t0 = time.perf_counter()
            loss, _ = pol(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    base = statistics.median(next(iter(runs.values()))[3])
    print(f"\nimage DP step, batch 64, two cameras + ee_pos + ft, U-Net (32, 64, 128), {steps} timed steps each")
    print(f"{'variant':<46} {'ms/step':>9} {'params M':>9} {'speed-up':>9}")
    rows = []
    for name, (pol, _, _, times) in runs.items():
        m = statistics.median(times)
        n = sum(p.numel() for p in pol.parameters()) / 1e6
        print(f"{name:<46} {m * 1e3:>9.0f} {n:>9.2f} {base / m:>8.2f}x")
        rows.append({"variant": name, "ms_per_step": round(m * 1e3, 1), "params_M": round(n, 2), "speedup": base / m})
    if csv_path:
        with open(csv_path, "w", newline="") as f:
            w = csv.DictWriter(f, list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        print(f"wrote {csv_path}")


def image_data_path(path: str, batches: int) -> None:
    """Where an image step's input time goes: the zarr read (once per run), window indexing, crop + normalise."""
    from training import data as data_lib
    from training.model import ObsEncoder

    t0 = time.perf_counter()
    data, ends = data_lib.read_replay_buffer(path)
    read_s = time.perf_counter() - t0
    spec = data_lib.infer_obs_spec(data)
    ds = data_lib.SequenceDataset(data, ends, np.arange(len(ends)), list(spec), 16, 2, 8)
    size = next(s["shape"][0] for s in spec.values() if s["image"])
    cfg = PolicyConfig(obs_spec=spec, action_dim=int(data["action"].shape[-1]), algo="dp", crop_shape=(size - 8,) * 2)
    enc = ObsEncoder(cfg).train()
    rng = np.random.default_rng(0)
    index_ms, crop_ms = [], []
    for _ in range(batches):
        t0 = time.perf_counter()
        b = ds.batch(rng.integers(0, len(ds), 64))
        t1 = time.perf_counter()
        for k in cfg.image_keys:
            enc._image(b["obs"][k])
        t2 = time.perf_counter()
        index_ms.append((t1 - t0) * 1e3)
        crop_ms.append((t2 - t1) * 1e3)
    mb = sum(v.nbytes for v in data.values()) / 2**20
    print(f"\ndata path on {path}: {len(ds)} windows, {mb:.0f} MB in memory")
    print(
        f"  zarr read + decompress, once per run: {read_s:.2f} s (no frame is decoded twice: the run holds the arrays)"
    )
    print(f"  window indexing per batch of 64: {statistics.median(index_ms):.2f} ms")
    print(f"  crop (uint8) + normalise per batch of 64, all cameras: {statistics.median(crop_ms):.2f} ms")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=20, help="timed steps per algorithm and configuration")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument(
        "--only", choices=list(CONFIGS) + ["none"], default=None, help="one DP-AG/DP configuration ('none': skip them)"
    )
    p.add_argument("--data", default=None, help="a zarr dataset: also time whole DP steps before/after")
    p.add_argument("--image", action="store_true", help="the image configurations, reduced one choice at a time")
    p.add_argument("--image-only", default=None, help="only image variants whose name contains this")
    p.add_argument("--image-data", default=None, help="an image zarr dataset: profile the data path")
    p.add_argument("--csv", default=None, help="write the image table to this CSV")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} threads, {a.steps} timed steps each (interleaved DP / DP-AG)")
    rows = []
    for name, (spec, batch) in CONFIGS.items():
        if a.only and name != a.only:
            continue
        models, opts = {}, {}
        for variant, kw in VARIANTS.items():
            torch.manual_seed(0)
            cfg = PolicyConfig(obs_spec=spec, action_dim=2, **CONFIG_MODEL.get(name, {}), **kw)
            models[variant] = DiffusionPolicy(cfg).train()
            opts[variant] = torch.optim.AdamW(models[variant].parameters(), lr=1e-4)
        data = make_batch(spec, batch, models["dp"].cfg)
        times = {v: [] for v in VARIANTS}
        for i in range(a.warmup + a.steps):
            for variant in VARIANTS:
                t0 = time.perf_counter()
                loss, _ = models[variant](data)
                opts[variant].zero_grad(set_to_none=True)
                loss.backward()
                opts[variant].step()
                if i >= a.warmup:
                    times[variant].append(time.perf_counter() - t0)
        rows.append((name, {v: statistics.median(t) * 1e3 for v, t in times.items()}))
    if rows:
        heads = "".join(f" {v + ' ms':>20}" for v in VARIANTS)
        print(f"\n{'configuration':<34}{heads} {'paper / DP':>11} {'reference / DP':>15}")
        for name, ms in rows:
            cells = "".join(f" {ms[v]:>20.1f}" for v in VARIANTS)
            print(f"{name:<34}{cells} {ms['dpag paper'] / ms['dp']:>10.2f}x {ms['dpag reference'] / ms['dp']:>14.2f}x")
    if a.data:
        dataset_steps(a.data, a.steps, a.warmup)
    if a.image:
        image_steps(a.steps, a.warmup, a.image_only, a.csv)
    if a.image_data:
        image_data_path(a.image_data, 20)


if __name__ == "__main__":
    main()
