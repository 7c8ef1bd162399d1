"""Train DP or DP-AG on a Diffusion Policy zarr dataset.

    python -m training.train --data X.zarr --algo dpag --preset paper --out RUN_DIR [--epochs N] [--seed S]
    torchrun --nproc_per_node 2 -m training.train ...      # DistributedDataParallel (gloo on the CPU)

RUN_DIR receives config.json, metrics.csv (every loss term and the validation action MSE of sampled chunks),
loss_curve.png and checkpoints/{latest,epoch_NNNN}.pt (state dicts only: torch.load(..., weights_only=True)).
Re-running the same command with --resume continues from checkpoints/latest.pt and reproduces an uninterrupted
run exactly: each epoch's shuffling and noise come from a generator seeded by (seed, epoch, rank).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from training import cli, diffusion
from training import data as data_lib
from training.config import PolicyConfig, TrainConfig
from training.model import EMA, DiffusionPolicy
from training.outputs import pyplot

METRIC_FIELDS = [
    "epoch",
    "step",
    "lr",
    "loss",
    "loss_dp",
    "loss_cont",
    "loss_kl",
    "loss_lh",
    "val_action_mse",
    "seconds",
    # DP-AG only, not in the loss: InfoNCE's value with aligned positives and orthogonal negatives (losses.
    # info_nce_floor), ||gamma sigma VJP|| / ||h|| and ||eps~ - eps_k|| / ||eps_k||, batch means
    "info_nce_floor",
    "vjp_step_to_feature",
    "eps_tilde_gap",
]


def cosine_with_warmup(warmup: int, total: int) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if step < warmup:
            return step / max(1, warmup)
        progress = (step - warmup) / max(1, total - warmup)
        return max(0.0, 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))

    return factor


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}/{epoch}/{rank}".encode()).digest()[:8], "little") >> 1


def to_device(batch: dict, device: torch.device) -> dict:
    return {"obs": {k: v.to(device) for k, v in batch["obs"].items()}, "action": batch["action"].to(device)}


def save_checkpoint(
    ckpt_dir: Path, model: torch.nn.Module, ema: EMA, opt, sched, epoch: int, step: int, numbered: bool = True
) -> None:
    """checkpoints/latest.pt (and epoch_NNNN.pt), state dicts only: what ``--resume`` and export read."""
    state = {
        "model": model.state_dict(),
        "ema": ema.state_dict(),
        "optimizer": opt.state_dict(),
        "lr_scheduler": sched.state_dict(),
        "epoch": epoch,
        "step": step,
    }
    if numbered:
        torch.save(state, ckpt_dir / f"epoch_{epoch + 1:04d}.pt")
    torch.save(state, ckpt_dir / "latest.pt")


def load_checkpoint(
    path: Path, model: torch.nn.Module, ema: EMA, opt, sched, device: torch.device | str = "cpu"
) -> tuple[int, int]:
    """Restore what :func:`save_checkpoint` wrote; returns (the epoch to start at, the step count)."""
    state = torch.load(path, map_location=device, weights_only=True)
    model.load_state_dict(state["model"])
    ema.load_state_dict(state["ema"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["lr_scheduler"])
    return int(state["epoch"]) + 1, int(state["step"])


def weights_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@torch.no_grad()
def validation_mse(
    policy: DiffusionPolicy,
    dataset: data_lib.SequenceDataset,
    batch_size: int,
    n_batches: int,
    steps: int,
    device: torch.device,
) -> float:
    """Action MSE (normalised units, whole horizon) of chunks sampled with fixed noise on held-out windows."""
    if len(dataset) == 0:
        return float("nan")
    gen = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(dataset), generator=gen)[: batch_size * n_batches]
    errs = []
    for chunk in idx.split(batch_size):
        b = to_device(dataset.batch(chunk.numpy()), device)
        cfg = policy.cfg
        n = diffusion.n_noise(steps, cfg.num_train_timesteps, cfg.student)
        noise = torch.randn(len(chunk), n, cfg.horizon, cfg.action_dim, generator=gen).to(device)
        pred = policy.predict_action(b["obs"], noise=noise, num_steps=steps, normalized=True)
        target = policy.encode_action(b["action"], b["obs"])
        errs.append(((pred - target) ** 2).mean(dim=(1, 2)))
    return float(torch.cat(errs).mean())


def plot_losses(
    csv_path: Path,
    png_path: Path,
    title: str,
    loss_keys: tuple[str, ...] = ("loss", "loss_dp", "loss_cont", "loss_kl", "loss_lh"),
    val_keys: tuple[str, ...] = ("val_action_mse",),
) -> None:
    """The training losses (left) and validation figures (right) of a metrics.csv, per epoch."""
    plt = pyplot()

    rows = list(csv.DictReader(open(csv_path)))
    if not rows:
        return
    ep = [int(r["epoch"]) for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for key in loss_keys:
        vals = [float(r[key]) if r[key] else float("nan") for r in rows]
        if not all(math.isnan(v) for v in vals):
            ax1.plot(ep, vals, label=key)
    ax1.set_xlabel("epoch"), ax1.set_ylabel("training loss"), ax1.set_yscale("symlog", linthresh=1e-2)
    ax1.legend(), ax1.grid(alpha=0.3)
    for key in val_keys:
        val = [(e, float(r[key])) for e, r in zip(ep, rows) if r[key] not in ("", "nan")]
        if val:
            ax2.plot(*zip(*val), marker="o", label=key)
    if len(val_keys) > 1:
        ax2.legend()
    ax2.set_xlabel("epoch"), ax2.set_ylabel("validation MSE (normalised)"), ax2.set_yscale("log")
    ax2.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


def parse_rename(text: str) -> dict[str, str]:
    """``FEATURE=KEY[,FEATURE=KEY...]`` as {feature: key}."""
    pairs = [item.split("=") for item in text.split(",") if item]
    bad = [item for item in pairs if len(item) != 2 or not all(item)]
    if bad:
        raise argparse.ArgumentTypeError(f"expected FEATURE=KEY[,FEATURE=KEY...], got {text!r}")
    return dict(pairs)


# PolicyConfig fields a training run does not take from its command line: the data gives the spec and the action
# size, and a distilled student's sampler fields are training.distill's
NOT_FLAGS = (
    "obs_spec",
    "action_dim",
    "consistency_timesteps",
    "consistency_sigma_data",
    "consistency_timestep_scaling",
    "progressive_timesteps",
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--data",
        required=True,
        help="a Diffusion Policy zarr (DESIGN.md §1), or a local LeRobotDataset directory (v3.0 or v2.1)",
    )
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/latest.pt")
    p.add_argument("--obs-keys", default=None, help="comma-separated observation keys (default: every data/ key)")
    p.add_argument(
        "--rename",
        type=parse_rename,
        default=None,
        metavar="FEATURE=KEY[,...]",
        help="a LeRobotDataset's feature names -> observation keys, e.g. observation.state=ee_pos (default: the "
        "name without its observation.images. or observation. prefix)",
    )
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--val-steps", type=int, default=10, help="denoising steps for validation sampling (DDIM)")
    p.add_argument("--task", default=None, help="task name recorded in the bundle's training summary")
    p.add_argument(
        "--recipe",
        default=None,
        help="a task's recipe (name in training/recipes/ or a JSON path): its fields are the defaults, "
        "flags given here override them",
    )
    cli.add_fields(p.add_argument_group("policy (training/config.py, PolicyConfig)"), PolicyConfig, NOT_FLAGS)
    cli.add_fields(p.add_argument_group("training (TrainConfig)"), TrainConfig, ("extra",))
    args = p.parse_args(argv)
    if args.recipe is not None:
        p.set_defaults(**recipe_flags(args.recipe, p))
        args = p.parse_args(argv)
    return args


RECIPES = Path(__file__).resolve().parent / "recipes"


def recipe_flags(name_or_path: str, parser: argparse.ArgumentParser | None = None) -> dict:
    """The ``flags`` of a recipe file: field names (and the CLI's own options, ``obs_keys``, ``task``) -> values.
    With ``parser``, a name it has no flag for is refused."""
    path = Path(name_or_path) if name_or_path.endswith(".json") else RECIPES / f"{name_or_path}.json"
    if not path.exists():
        known = sorted(q.stem for q in RECIPES.glob("*.json"))
        raise SystemExit(f"no recipe {name_or_path!r}: known recipes are {known} (or give a .json path)")
    flags = json.loads(path.read_text())["flags"]
    if parser is not None:
        dests = {a.dest for a in parser._actions}
        unknown = sorted(k for k in flags if k not in dests)
        if unknown:
            raise SystemExit(f"recipe {path.name}: {unknown} name no field or option of python -m training.train")
    return flags


def build_configs(args: argparse.Namespace, obs_spec: dict, action_dim: int) -> tuple[PolicyConfig, TrainConfig]:
    pcfg = PolicyConfig(obs_spec=obs_spec, action_dim=action_dim, **cli.overrides(args, PolicyConfig))
    tdefaults = {}
    if any(s["image"] for s in obs_spec.values()):
        tdefaults["batch_size"] = 64
    demos = data_lib.collection_attrs(args.data)
    extra = {"task": args.task or demos.get("task") or Path(args.data).stem}
    extra.update({k: demos[k] for k in ("seeds_tried", "dart_std") if k in demos})
    tcfg = TrainConfig(**{**tdefaults, **cli.overrides(args, TrainConfig)}, extra=extra)
    if isinstance(tcfg.betas, list):
        tcfg.betas = tuple(tcfg.betas)
    return pcfg, tcfg


def run_configs(args: argparse.Namespace, data: dict, out: Path) -> tuple[PolicyConfig, TrainConfig]:
    """The run's configs: from its config.json when resuming (``--epochs`` may extend it), else from the flags."""
    if not args.resume:
        return build_configs(args, data_lib.infer_obs_spec(data), int(data["action"].shape[-1]))
    saved = json.loads((out / "config.json").read_text())
    pcfg = PolicyConfig.from_dict(saved["policy"])
    tcfg = TrainConfig(**saved["train"])
    if args.epochs is not None:
        tcfg.epochs = args.epochs
    tcfg.betas = tuple(tcfg.betas)
    return pcfg, tcfg


def normalized_policy(pcfg: PolicyConfig, data: dict, train_set: data_lib.SequenceDataset) -> DiffusionPolicy:
    """A fresh policy with the demonstrations' normaliser statistics."""
    policy = DiffusionPolicy(pcfg)
    stats = data_lib.normalizer_stats(
        data,
        pcfg.obs_spec,
        pcfg.obs_min_range,
        pcfg.relative_features,
        pcfg.obs_relative_order,
        pcfg.obs_relative_range,
    )
    if pcfg.action_relative_to:
        stats["action_relative"] = data_lib.action_relative_stats(train_set, pcfg.action_relative_to, pcfg.action_dim)
    policy.set_normalizer(stats)
    return policy


def write_run_config(out: Path, args: argparse.Namespace, pcfg, tcfg, n_episodes: int, split, world: int) -> None:
    (out / "config.json").write_text(
        json.dumps(
            {
                "policy": dataclasses.asdict(pcfg),
                "train": dataclasses.asdict(tcfg),
                "data": {
                    "path": str(args.data),
                    "rename": args.rename,
                    "episodes": n_episodes,
                    "train_episodes": len(split[0]),
                    "val_episodes": len(split[1]),
                },
                "world_size": world,
            },
            indent=2,
        )
    )


@dataclasses.dataclass
class Trainer:
    """What one epoch needs: the policy (and its DDP wrapper), its EMA, optimiser and schedule, the windows."""

    policy: DiffusionPolicy
    model: torch.nn.Module
    ema: EMA
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    train_set: data_lib.SequenceDataset
    val_set: data_lib.SequenceDataset
    tcfg: TrainConfig
    device: torch.device
    rank: int
    world: int

    @property
    def per_rank(self) -> int:
        return len(self.train_set) // self.world

    def epoch(self, epoch: int, step: int) -> tuple[dict, int]:
        """One pass over this rank's share of the windows: the metrics row (without validation) and the step."""
        tcfg, cfg = self.tcfg, self.policy.cfg
        torch.manual_seed(epoch_seed(tcfg.seed, epoch, self.rank))
        perm = torch.randperm(
            len(self.train_set), generator=torch.Generator().manual_seed(epoch_seed(tcfg.seed, epoch, -1))
        )
        mine = perm[self.rank * self.per_rank : (self.rank + 1) * self.per_rank]
        self.model.train()
        sums: dict[str, float] = {}
        count = 0
        for idx in mine.split(tcfg.batch_size):
            if len(idx) < 2 and cfg.algo == "dpag":
                continue  # InfoNCE needs a batch of at least two
            loss, terms = self.model(to_device(self.train_set.batch(idx.numpy()), self.device))
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            self.sched.step()
            self.ema.update(self.policy)
            step += 1
            count += 1
            for k, v in {"loss": loss, **terms}.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
        row = {"epoch": epoch, "step": step, "lr": self.sched.get_last_lr()[0]}
        row.update({k: v / max(count, 1) for k, v in sums.items()})
        return row, step


def train_epochs(
    t: Trainer, start_epoch: int, step: int, val_steps: int, ckpt_dir: Path, metrics_path: Path, main_proc: bool
) -> dict:
    """The epochs from ``start_epoch``: each one's metrics row (validated every ``val_every``) appended to
    metrics.csv and a checkpoint every ``checkpoint_every``, by the main process; returns the last row."""
    tcfg = t.tcfg
    bar = tqdm(
        range(start_epoch, tcfg.epochs),
        disable=not main_proc,
        desc="train",
        unit="epoch",
        initial=start_epoch,
        total=tcfg.epochs,
    )
    row: dict = {}
    for epoch in bar:
        t0 = time.time()
        row, step = t.epoch(epoch, step)
        last = epoch + 1 == tcfg.epochs
        if main_proc and ((epoch + 1) % tcfg.val_every == 0 or last):
            val_set = t.val_set if len(t.val_set) else t.train_set
            row["val_action_mse"] = validation_mse(
                t.ema.model, val_set, tcfg.batch_size, tcfg.val_batches, val_steps, t.device
            )
        row["seconds"] = time.time() - t0
        if main_proc:
            with open(metrics_path, "a", newline="") as f:
                csv.DictWriter(f, METRIC_FIELDS).writerow(row)
            bar.set_postfix(
                loss=f"{row.get('loss', float('nan')):.4f}", val=f"{row.get('val_action_mse', float('nan')):.4f}"
            )
            if (epoch + 1) % tcfg.checkpoint_every == 0 or last:
                save_checkpoint(ckpt_dir, t.policy, t.ema, t.opt, t.sched, epoch, step)
    bar.close()
    return row


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("gloo" if args.device == "cpu" else "nccl")
    device = torch.device(args.device if world == 1 or args.device == "cpu" else f"cuda:{os.environ['LOCAL_RANK']}")
    out = Path(args.out)
    ckpt_dir = out / "checkpoints"
    latest = ckpt_dir / "latest.pt"

    keys = args.obs_keys.split(",") if args.obs_keys else None
    data, ends = data_lib.read_demonstrations(args.data, keys, args.rename)
    if args.resume and not latest.exists():
        raise SystemExit(f"--resume: {latest} does not exist (no checkpoint yet); run without --resume to start")
    pcfg, tcfg = run_configs(args, data, out)
    train_eps, val_eps = data_lib.split_episodes(len(ends), tcfg.val_ratio, tcfg.seed)

    def mk(eps: np.ndarray) -> data_lib.SequenceDataset:
        return data_lib.SequenceDataset(
            data, ends, eps, list(pcfg.obs_spec), pcfg.horizon, pcfg.n_obs_steps, pcfg.n_action_steps
        )

    train_set, val_set = mk(train_eps), mk(val_eps)
    if len(train_set) == 0:
        raise SystemExit(f"{args.data}: no training windows (episodes shorter than the horizon?)")

    torch.manual_seed(tcfg.seed)
    policy = normalized_policy(pcfg, data, train_set).to(device)
    ema = EMA(policy, tcfg.ema_power, tcfg.ema_max_decay)
    model = torch.nn.parallel.DistributedDataParallel(policy) if world > 1 else policy
    opt = torch.optim.AdamW(
        policy.parameters(), lr=tcfg.lr, betas=tcfg.betas, weight_decay=tcfg.weight_decay, fused=True
    )
    steps_per_epoch = max(1, math.ceil(len(train_set) // world / tcfg.batch_size))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_with_warmup(tcfg.warmup_steps, steps_per_epoch * tcfg.epochs))
    trainer = Trainer(policy, model, ema, opt, sched, train_set, val_set, tcfg, device, rank, world)

    start_epoch, step = 0, 0
    if args.resume:
        start_epoch, step = load_checkpoint(latest, policy, ema, opt, sched, device)

    main_proc = rank == 0
    metrics_path = out / "metrics.csv"
    if main_proc:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        write_run_config(out, args, pcfg, tcfg, len(ends), (train_eps, val_eps), world)
        if not args.resume:
            with open(metrics_path, "w", newline="") as f:
                csv.writer(f).writerow(METRIC_FIELDS)
        n_params = sum(p.numel() for p in policy.parameters())
        print(
            f"{pcfg.algo}/{pcfg.preset}: {n_params / 1e6:.2f} M parameters, {len(train_eps)} train / "
            f"{len(val_eps)} val episodes, {len(train_set)} windows, {steps_per_epoch} steps/epoch x {world} "
            f"process(es) on {device}",
            flush=True,
        )

    row = train_epochs(trainer, start_epoch, step, args.val_steps, ckpt_dir, metrics_path, main_proc)

    if world > 1:
        print(f"rank {rank} weights sha256 {weights_digest(policy)}", flush=True)
        dist.barrier()
        dist.destroy_process_group()
    if main_proc:
        plot_losses(metrics_path, out / "loss_curve.png", f"{pcfg.algo} ({pcfg.preset}) on {Path(args.data).name}")
        print_summary(out, row)
    return 0


def print_summary(out: Path, row: dict) -> None:
    width = max(len(k) for k in METRIC_FIELDS)
    print("\n" + "-" * (width + 16))
    for k in METRIC_FIELDS:
        v = row.get(k, "")
        print(f"{k:<{width}}  {v:>12.6g}" if isinstance(v, float) else f"{k:<{width}}  {v!s:>12}")
    print("-" * (width + 16))
    print(f"run dir: {out}   (metrics.csv, loss_curve.png, checkpoints/latest.pt)")


if __name__ == "__main__":
    sys.exit(main())
