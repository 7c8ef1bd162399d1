"""Distil a trained DP or DP-AG policy into a few-step student.

    python -m training.distill RUN_DIR --out RUN_DIR_student [--epochs 20] [--teacher-steps 16] [--method kd] [--resume]
    python -m training.distill RUN_DIR --out RUN_DIR_8 --method progressive            # 16 steps -> 8
    python -m training.distill RUN_DIR_8 --out RUN_DIR_4 --method progressive          # 8 -> 4
    python -m training.export RUN_DIR_student --out models/NAME/VERSION      # serves the student's default steps

The method is consistency distillation (Song et al., "Consistency Models", ICML 2023, Algorithm 2), as
Consistency Policy (Prasad et al., RSS 2024) applies it to Diffusion Policy, in the discrete-time, epsilon-
prediction form of Latent Consistency Models (Luo et al., 2023):

- the student is the teacher's network, initialised from the teacher's EMA weights; its consistency function is
  f(x_t, t) = c_skip(t) x_t + c_out(t) x0(x_t, eps_student), with f(x, 0) = x (`server.sampler.Consistency`);
- the grid is the teacher's DDIM grid (``--teacher-steps``, 16: timesteps 0, 6, ..., 90 of 100); each step takes
  a demonstrated chunk, noises it to a random grid timestep t_{n+1}, runs one DDIM step of the teacher to t_n,
  and pulls f_student(x_{t_{n+1}}) toward f_target(x_{t_n}), the target being an EMA of the student (decay
  ``--target-ema``) with no gradient; the loss is the squared error over the chunk;
- sampling: n steps spread over the grid from its top, each x0 = f(x_t, t), re-noised to the next with a fresh
  draw (multistep consistency sampling). The exported weights are the target network's.

Kept from those papers: the objective, the EMA target, the boundary condition, the teacher-solver step between
adjacent grid points and multistep sampling. Changed: the teacher's own DDPM squaredcos schedule and DDIM as the
ODE solver (Consistency Policy uses EDM's Karras sigmas and Heun), squared error instead of a pseudo-Huber or
LPIPS distance, and the observation encoder frozen at the teacher's weights (the student learns the U-Net only,
so the conditioning is computed once per batch for teacher, student and target).

``--method kd`` trains the one-step map alone by knowledge distillation (Luhman & Luhman, 2021): f(x_T, t_top)
regressed onto the teacher's DDIM chunk from the same x_T, which is the 1-step student's own sampling path and
its validation gap to the teacher. It needs a teacher's whole chain per batch (N network calls without
gradient), and the student's other grid timesteps keep the teacher's x0 estimate.

``--method progressive`` is progressive distillation (Salimans & Ho, "Progressive Distillation for Fast Sampling
of Diffusion Models", ICLR 2022, Algorithm 2): the student samples DDIM at every ``--speedup``-th timestep of its
teacher's sampler (from the top), and each student step is fitted to that many teacher steps. A batch noises
demonstrated chunks to a random student timestep, runs the teacher's steps from there without gradient, and
regresses the student's x0 estimate onto the x0 whose one DDIM step lands where the teacher's did, with the
paper's truncated-SNR weight max(SNR_t, 1). A progressive student is a teacher for the next stage, so halving
twice turns DDIM-16 into 4 steps. Kept from the paper: the target, the weighting, the initialisation from the
teacher, stage by stage. Changed: epsilon prediction instead of v (the teacher's network; the top timestep's
alpha-bar is 0.02, not 0), the teacher's DDIM-16 grid instead of a continuous-time one, the observation
encoder frozen at the teacher's, and the student's x0 left unclipped until the answer
(`server.sampler.Progressive`).

OUT receives config.json (the student's PolicyConfig: the teacher's, plus its grid), metrics.csv (loss;
val_action_mse of the student's chunks at its default steps against the demonstrations; val_teacher_mse against
its teacher's chunk from the same x_T), loss_curve.png and checkpoints/{latest,epoch_NNNN}.pt, in training.train's
format, so ``--resume``, ``training.export`` and ``training.learning_curve`` take it as they take a run.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from server.sampler import Consistency, Progressive
from server.sampler import timesteps as sampler_timesteps
from training import cli, diffusion
from training import data as data_lib
from training.config import PolicyConfig
from training.export import load_policy
from training.model import EMA, DiffusionPolicy
from training.train import (
    cosine_with_warmup,
    epoch_seed,
    load_checkpoint,
    plot_losses,
    save_checkpoint,
    validation_mse,
)

METRIC_FIELDS = ["epoch", "step", "lr", "loss", "val_action_mse", "val_teacher_mse", "seconds"]
#: consistency: consistency distillation (the default, above); kd: knowledge distillation (Luhman & Luhman,
#: "Knowledge Distillation in Iterative Generative Models for Improved Sampling Speed", 2021): the student's
#: one-step map f(x_T, t_top) regressed onto the teacher's whole DDIM chunk from the same x_T ~ N(0, I);
#: progressive: progressive distillation (Salimans & Ho 2022), DDIM at every speedup-th teacher timestep
METHODS = ("consistency", "kd", "progressive")


@dataclass
class DistillConfig:
    epochs: int = 20
    # what the student is trained to match: consistency distillation, knowledge distillation of the one-step map, or
    # progressive distillation (METHODS)
    method: str = field(default="consistency", metadata={"choices": METHODS})
    batch_size: int = 64
    lr: float = 1e-4  # AdamW; cosine decay after the warm-up
    warmup_steps: int = 100
    weight_decay: float = 1e-6
    teacher_steps: int = 16  # the grid: the teacher's DDIM-N timesteps (16: the teacher's serving default)
    speedup: int = 2  # progressive: the teacher's steps each student step is fitted to (the paper halves: 2)
    target_ema: float = 0.95  # the target network's EMA decay (LCM's 0.95)
    sigma_data: float = 0.5  # the boundary scalings' constants (LCM's)
    timestep_scaling: float = 10.0
    val_every: int = 1
    val_batches: int = 2
    checkpoint_every: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        counts = ("epochs", "batch_size", "teacher_steps", "speedup", "val_every", "val_batches", "checkpoint_every")
        for name in counts:
            if getattr(self, name) < (0 if name == "epochs" else 1):
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.teacher_steps < 2:
            raise ValueError(f"teacher_steps must be at least 2 (a grid of two timesteps), got {self.teacher_steps}")
        if not 0.0 <= self.target_ema < 1.0:
            raise ValueError(f"target_ema must be in [0, 1), got {self.target_ema}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr}")


def teacher_path(teacher: PolicyConfig, dcfg: DistillConfig) -> list[int]:
    """The timesteps the teacher's sampler visits, first to last: its DDIM-``teacher_steps`` grid, or a
    progressive student's own timesteps."""
    if isinstance(teacher.student, Progressive):
        return teacher.student.visited(len(teacher.student.timesteps))
    return sampler_timesteps(dcfg.teacher_steps, teacher.num_train_timesteps)


def student_config(teacher: PolicyConfig, dcfg: DistillConfig) -> PolicyConfig:
    """The teacher's config with the student's sampler: the consistency grid of the teacher's DDIM (1 step by
    default), or every ``speedup``-th timestep of the teacher's path (progressive; all of them by default)."""
    if teacher.student is not None and not (dcfg.method == "progressive" and isinstance(teacher.student, Progressive)):
        raise SystemExit(
            f"the teacher is already a {type(teacher.student).__name__.lower()} student; distil from a DDPM-trained"
            " run (a progressive student teaches only the next progressive stage)"
        )
    path = teacher_path(teacher, dcfg)
    d = dataclasses.asdict(teacher)
    if dcfg.method == "progressive":
        if len(path) % dcfg.speedup:
            raise SystemExit(f"--speedup {dcfg.speedup} must divide the teacher's {len(path)} steps")
        mine = tuple(sorted(path[:: dcfg.speedup]))
        d.update(progressive_timesteps=mine, num_inference_steps=len(mine))
    else:
        d.update(
            consistency_timesteps=tuple(sorted(path)),
            consistency_sigma_data=dcfg.sigma_data,
            consistency_timestep_scaling=dcfg.timestep_scaling,
            num_inference_steps=1,
        )
    return PolicyConfig.from_dict(d)


def alphas_to_clean(policy: DiffusionPolicy) -> torch.Tensor:
    """alpha-bar per timestep, with index num_train_timesteps standing for the clean chunk (alpha-bar 1)."""
    return torch.cat([policy.alphas_cumprod, torch.ones(1, dtype=policy.alphas_cumprod.dtype)])


def teacher_ddim_step(
    teacher: DiffusionPolicy, x: torch.Tensor, t_hi: torch.Tensor, t_lo: torch.Tensor, cond: torch.Tensor
) -> torch.Tensor:
    """One step of the teacher's sampler from t_hi to t_lo (per row; num_train_timesteps: the clean chunk): DDIM
    with x0 clipped as its sampler clips it, or a progressive student's unclipped step."""
    cfg = teacher.cfg
    ac = alphas_to_clean(teacher).to(x.dtype)
    clip = None if isinstance(cfg.student, Progressive) else cfg.clip_sample_range
    eps = cfg.sample_eps_scale * teacher.unet(x, t_hi, cond)
    return diffusion.ddim_step(x, eps, ac[t_hi].view(-1, 1, 1), ac[t_lo].view(-1, 1, 1), clip)


def consistency_output(
    policy: DiffusionPolicy, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, consistency: Consistency
) -> torch.Tensor:
    eps = policy.cfg.sample_eps_scale * policy.unet(x, t, cond)
    return diffusion.consistency_function(x, eps, t, policy.alphas_cumprod, consistency)


def distillation_loss(
    student: DiffusionPolicy,
    target: DiffusionPolicy,
    teacher: DiffusionPolicy,
    batch: dict,
    generator: torch.Generator,
) -> torch.Tensor:
    """Consistency distillation on one batch: || f_student(x_{t_n+1}) - f_target(DDIM_teacher(x_{t_n+1})) ||^2."""
    consistency = student.cfg.student
    assert isinstance(consistency, Consistency)
    grid = torch.tensor(consistency.timesteps, dtype=torch.long)
    with torch.no_grad():
        teacher.obs_encoder.train()  # the teacher's augmentation (random crop, observation noise), frozen weights
        cond = teacher.global_cond(batch["obs"])
        teacher.obs_encoder.eval()
        a0 = teacher.encode_action(batch["action"], batch["obs"])
        n = torch.randint(0, len(grid) - 1, (len(a0),), generator=generator)
        t_hi, t_lo = grid[n + 1], grid[n]
        noise = torch.randn(a0.shape, generator=generator).to(a0)
        x_hi = diffusion.add_noise(a0, noise, t_hi, teacher.alphas_cumprod.to(a0.dtype))
        x_lo = teacher_ddim_step(teacher, x_hi, t_hi, t_lo, cond)
        goal = consistency_output(target, x_lo, t_lo, cond, consistency)
    pred = consistency_output(student, x_hi, t_hi, cond, consistency)
    return ((pred - goal) ** 2).mean()


def kd_loss(
    student: DiffusionPolicy, teacher: DiffusionPolicy, batch: dict, generator: torch.Generator, teacher_steps: int
) -> torch.Tensor:
    """Knowledge distillation on one batch: || f_student(x_T, t_top) - DDIM-N_teacher(x_T) ||^2, x_T ~ N(0, I)."""
    consistency = student.cfg.student
    assert isinstance(consistency, Consistency)
    cfg = teacher.cfg
    with torch.no_grad():
        teacher.obs_encoder.train()
        cond = teacher.global_cond(batch["obs"])
        teacher.obs_encoder.eval()
        x_t = torch.randn(len(cond), cfg.horizon, cfg.action_dim, generator=generator)
        ac = teacher.alphas_cumprod.double().numpy()

        def eps(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return cfg.sample_eps_scale * teacher.unet(x, t, cond)

        goal = diffusion.sample(eps, x_t[:, None], teacher_steps, ac, cfg.clip_sample_range)
    top = torch.full((len(cond),), consistency.timesteps[-1], dtype=torch.long)
    return ((consistency_output(student, x_t, top, cond, consistency) - goal) ** 2).mean()


def progressive_loss(
    student: DiffusionPolicy, teacher: DiffusionPolicy, batch: dict, generator: torch.Generator, path: list[int]
) -> torch.Tensor:
    """Progressive distillation on one batch: max(SNR_t, 1) || x0_student(x_t) - x0~ ||^2, x0~ being the x0 whose
    DDIM step from x_t lands on the teacher's ``speedup`` steps' x_next: (x_next - s x_t) / (sqrt(a_next) -
    s sqrt(a_t)), s = sqrt((1 - a_next) / (1 - a_t)); at the last step (a_next = 1) x0~ is the teacher's chunk."""
    cfg = teacher.cfg
    mine = student.cfg.student
    assert isinstance(mine, Progressive)
    speedup = len(path) // len(mine.timesteps)
    clean = cfg.num_train_timesteps
    along = torch.tensor([*path, clean], dtype=torch.long)
    with torch.no_grad():
        teacher.obs_encoder.train()
        cond = teacher.global_cond(batch["obs"])
        teacher.obs_encoder.eval()
        a0 = teacher.encode_action(batch["action"], batch["obs"])
        ac = alphas_to_clean(teacher).to(a0.dtype)
        first = torch.randint(0, len(mine.timesteps), (len(a0),), generator=generator) * speedup
        t = along[first]
        noise = torch.randn(a0.shape, generator=generator).to(a0)
        x_t = diffusion.add_noise(a0, noise, t, ac)
        x = x_t
        for i in range(speedup):
            x = teacher_ddim_step(teacher, x, along[first + i], along[first + i + 1], cond)
        t_next = along[first + speedup]
        landed = t_next.eq(clean).view(-1, 1, 1)
        x = torch.where(landed, x.clamp(-cfg.clip_sample_range, cfg.clip_sample_range), x)
        a_t, a_next = ac[t].view(-1, 1, 1), ac[t_next].view(-1, 1, 1)
        s = ((1 - a_next) / (1 - a_t)).sqrt()
        goal = (x - s * x_t) / (a_next.sqrt() - s * a_t.sqrt())
        weight = (a_t / (1 - a_t)).clamp(min=1.0)
    eps = student.cfg.sample_eps_scale * student.unet(x_t, t, cond)
    x0 = (x_t - (1 - a_t).sqrt() * eps) / a_t.sqrt()
    return (weight * (x0 - goal) ** 2).mean()


@torch.no_grad()
def teacher_gap(
    student: DiffusionPolicy,
    teacher: DiffusionPolicy,
    dataset: data_lib.SequenceDataset,
    batch_size: int,
    n_batches: int,
    student_steps: int,
    teacher_steps: int,
) -> float:
    """MSE (normalised units) between the student's chunk and its teacher's chunk from the same x_T, on
    fixed held-out windows."""
    if len(dataset) == 0:
        return float("nan")
    gen = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(dataset), generator=gen)[: batch_size * n_batches]
    cfg = student.cfg
    errs = []
    for chunk in idx.split(batch_size):
        obs = dataset.batch(chunk.numpy())["obs"]
        rows = diffusion.n_noise(student_steps, cfg.num_train_timesteps, cfg.student)
        noise = torch.randn(len(chunk), rows, cfg.horizon, cfg.action_dim, generator=gen)
        mine = student.predict_action(obs, noise=noise, num_steps=student_steps, normalized=True)
        theirs = teacher.predict_action(obs, noise=noise[:, :1], num_steps=teacher_steps, normalized=True)
        errs.append(((mine - theirs) ** 2).mean(dim=(1, 2)))
    return float(torch.cat(errs).mean())


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m training.distill", description=__doc__.split("\n\n")[0])
    p.add_argument("teacher", type=Path, help="the teacher's run directory (training.train's OUT)")
    p.add_argument("--out", type=Path, required=True, help="the student's run directory")
    p.add_argument("--checkpoint", type=Path, default=None, help="the teacher's checkpoint (default: latest.pt)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/latest.pt")
    cli.add_fields(p, DistillConfig)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out, latest = args.out, args.out / "checkpoints" / "latest.pt"
    teacher, tconfig = load_policy(args.teacher, args.checkpoint)
    teacher.requires_grad_(False)
    overrides = cli.overrides(args, DistillConfig)
    if args.resume:
        saved = json.loads((out / "config.json").read_text())
        dcfg = DistillConfig(**{**saved["distill"], **{k: v for k, v in overrides.items() if k == "epochs" and v}})
    else:
        dcfg = DistillConfig(**overrides)
    scfg = student_config(teacher.cfg, dcfg)
    path = teacher_path(teacher.cfg, dcfg)
    student_steps = scfg.num_inference_steps
    data_info = tconfig["data"]
    data, ends = data_lib.read_demonstrations(data_info["path"], list(scfg.obs_spec), data_info.get("rename"))
    ttrain = tconfig["train"]
    train_eps, val_eps = data_lib.split_episodes(len(ends), ttrain["val_ratio"], ttrain["seed"])

    def windows(eps: np.ndarray) -> data_lib.SequenceDataset:
        return data_lib.SequenceDataset(
            data, ends, eps, list(scfg.obs_spec), scfg.horizon, scfg.n_obs_steps, scfg.n_action_steps
        )

    train_set, val_set = windows(train_eps), windows(val_eps)
    val_set = val_set if len(val_set) else train_set
    student = DiffusionPolicy(scfg)
    student.load_state_dict(teacher.state_dict())
    student.obs_encoder.requires_grad_(False)
    target = EMA(student, power=0.75, max_decay=dcfg.target_ema)
    params = [p for p in student.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=dcfg.lr, weight_decay=dcfg.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(train_set) / dcfg.batch_size))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_with_warmup(dcfg.warmup_steps, steps_per_epoch * dcfg.epochs))
    start_epoch, step = 0, 0
    if args.resume:
        start_epoch, step = load_checkpoint(latest, student, target, opt, sched)
    latest.parent.mkdir(parents=True, exist_ok=True)
    config = {
        "policy": dataclasses.asdict(scfg),
        "train": ttrain,
        "distill": dataclasses.asdict(dcfg),
        "teacher": {"run": str(args.teacher), "checkpoint": str(args.checkpoint or "latest.pt")},
        "data": data_info,
    }
    (out / "config.json").write_text(json.dumps(config, indent=2))
    metrics_path = out / "metrics.csv"
    if not args.resume:
        with open(metrics_path, "w", newline="") as f:
            csv.writer(f).writerow(METRIC_FIELDS)
    print(
        f"distilling {args.teacher} ({teacher.cfg.algo}, {len(path)} steps) into a {dcfg.method} student of"
        f" {student_steps} steps by default: "
        f"{len(train_set)} windows, {steps_per_epoch} steps/epoch",
        flush=True,
    )
    row: dict = {}
    bar = tqdm(range(start_epoch, dcfg.epochs), desc="distill", unit="epoch", initial=start_epoch, total=dcfg.epochs)
    for epoch in bar:
        t0 = time.time()
        gen = torch.Generator().manual_seed(epoch_seed(dcfg.seed, epoch, 0))
        perm = torch.randperm(len(train_set), generator=gen)
        student.train()
        total, count = 0.0, 0
        for idx in perm.split(dcfg.batch_size):
            batch = train_set.batch(idx.numpy())
            if dcfg.method == "kd":
                loss = kd_loss(student, teacher, batch, gen, dcfg.teacher_steps)
            elif dcfg.method == "progressive":
                loss = progressive_loss(student, teacher, batch, gen, path)
            else:
                loss = distillation_loss(student, target.model, teacher, batch, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            target.update(student)
            step += 1
            total, count = total + float(loss.detach()), count + 1
        row = {"epoch": epoch, "step": step, "lr": sched.get_last_lr()[0], "loss": total / max(count, 1)}
        if (epoch + 1) % dcfg.val_every == 0 or epoch + 1 == dcfg.epochs:
            cpu = torch.device("cpu")
            row["val_action_mse"] = validation_mse(
                target.model, val_set, dcfg.batch_size, dcfg.val_batches, student_steps, cpu
            )
            row["val_teacher_mse"] = teacher_gap(
                target.model, teacher, val_set, dcfg.batch_size, dcfg.val_batches, student_steps, len(path)
            )
        row["seconds"] = time.time() - t0
        with open(metrics_path, "a", newline="") as f:
            csv.DictWriter(f, METRIC_FIELDS).writerow(row)
        bar.set_postfix(loss=f"{row['loss']:.5f}", teacher_gap=f"{row.get('val_teacher_mse', float('nan')):.4f}")
        if (epoch + 1) % dcfg.checkpoint_every == 0 or epoch + 1 == dcfg.epochs:
            save_checkpoint(latest.parent, student, target, opt, sched, epoch, step)
    bar.close()
    if not latest.exists():  # nothing trained (0 epochs): the student is the teacher's weights
        save_checkpoint(latest.parent, student, target, opt, sched, -1, 0, numbered=False)
    plot_losses(
        metrics_path,
        out / "loss_curve.png",
        f"{dcfg.method} distillation of {args.teacher.name}",
        loss_keys=("loss",),
        val_keys=("val_action_mse", "val_teacher_mse"),
    )
    print(f"\n{'epoch':>6} {'loss':>10} {'val_action_mse':>15} {'val_teacher_mse':>16}")
    if row:
        print(
            f"{row['epoch']:>6} {row['loss']:>10.5f} {row.get('val_action_mse', float('nan')):>15.5f} "
            f"{row.get('val_teacher_mse', float('nan')):>16.5f}"
        )
    print(f"run dir: {out}   (metrics.csv, loss_curve.png, checkpoints/latest.pt)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
