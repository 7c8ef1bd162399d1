"""What a policy's action follows (prints, asserts nothing): the gain of a bundle's first executed row to each
low-dim observation key, beside the expert's own gain, on the states of held-out expert episodes.

    python -m bench.sensitivity BUNDLE_DIR --task candy_push [--when pushing] [--episodes 4] [--csv OUT]
    python -m bench.sensitivity --regression DEMOS.zarr --task candy_push ...   (a plain regression, no diffusion)

At every ``--every``-th tick of ``--episodes`` expert episodes (seeds 2000...), each coordinate of each low-dim key
is shifted by ``--delta`` in every observation frame the policy sees (an object that is elsewhere, not a glitch),
and the first executed row's change over ``--delta`` is one column of the policy's Jacobian. The expert's Jacobian
is measured the same way on a copy of the expert (its state machine and random stream included), fed the shifted
newest observation. Per key, the Frobenius norms of both are reported (median and p90 over states), and the
policy's error ||J_policy - J_expert|| against ||J_expert||.

A policy that copies its own proprioception (behaviour cloning's copycat shortcut) shows a large gain to that key
where the expert's is small, and a small gain to the key the expert acts on. ``--when ATTR`` keeps the states
where the expert's attribute ATTR is truthy (candy_push: ``pushing``, the pusher on a candy). ``--lateral`` (with
``--when pushing``) adds the gain across the push line, the one component of the push a demonstration can
teach: along it, the pusher touches the candy in every demonstration, so "follow the candy" and "follow
yourself" give the same labels there, and a norm over both directions counts that ambiguity as copying.

``--regression DEMOS``: instead of a bundle, measure a plain MLP (3 x 512, Mish) fitted by least squares to the
expert's action from the same observation window of DEMOS, for ``--regression-epochs``: whether a shortcut belongs
to the diffusion policy or to what the demonstrations teach any regression.
"""

from __future__ import annotations

import argparse
import copy
import csv
from pathlib import Path

import numpy as np

import sim_robot
from client.protocol import executed_rows
from devkit.sensitivity import across_gains, expert_jacobian, policy_jacobian, summarise
from server.bundle import read_bundle
from server.runtime import OrtPolicy
from sim_robot.rollout import Episode
from training.outputs import write_csv_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", nargs="?", help="a bundle directory (or give --regression)")
    ap.add_argument("--regression", metavar="DEMOS", help="measure a plain MLP regression fitted to these demos")
    ap.add_argument("--regression-epochs", type=int, default=100)
    ap.add_argument("--regression-obs-steps", type=int, default=2, help="the regression's observation window")
    add_regression_options(ap)
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=4, help="expert episodes, seeds 2000...")
    ap.add_argument("--every", type=int, default=3, help="measure every k-th tick")
    ap.add_argument("--delta", type=float, default=0.005, help="shift per coordinate, in the key's units")
    ap.add_argument("--samples", type=int, default=8, help="noise seeds averaged per prediction")
    ap.add_argument("--when", metavar="ATTR", help="only states where the expert's attribute ATTR is truthy")
    ap.add_argument(
        "--coords",
        nargs="+",
        default=[],
        metavar="KEY=I,J",
        help="shift only these coordinates of KEY (candy_push: ee_pos=0,1, as the demonstrations span 4 mm of its z)",
    )
    ap.add_argument(
        "--lateral",
        action="store_true",
        help="also the gains across the push line (candy_push: the expert's push_axis; the candy being pushed)",
    )
    ap.add_argument("--label", help="the rows' name in --csv (default: the bundle's directory name)")
    ap.add_argument("--csv", help="add one row per key to this CSV (replacing this bundle's rows for --when)")
    a = ap.parse_args()
    if (a.bundle is None) == (a.regression is None):
        raise SystemExit("give a bundle directory or --regression DEMOS, not both")
    if a.bundle:
        b = read_bundle(a.bundle)
        obs_spec, n_obs_steps, name = b.obs_spec, b.n_obs_steps, f"bundle {b.name}/{b.version}"
        first_row = bundle_first_row(OrtPolicy(b, intra_op_threads=1), a.samples)
    else:
        obs_spec, n_obs_steps = sim_robot.make(a.task).obs_spec, a.regression_obs_steps
        first_row, fit = regression_first_row(
            a.regression, obs_spec, n_obs_steps, a.regression_epochs, **regression_options(a)
        )
        name = f"MLP regression on {Path(a.regression).name} ({a.regression_epochs} epochs, {fit})"
    keys = sorted(k for k, s in obs_spec.items() if not s["image"])
    coords = {k: list(range(int(np.prod(obs_spec[k]["shape"])))) for k in keys}
    for item in a.coords:
        key, _, idx = item.partition("=")
        if key not in coords:
            raise SystemExit(f"--coords {item!r}: {key!r} is not a low-dim key ({keys})")
        coords[key] = [int(i) for i in idx.split(",")]
    jac = {k: {"policy": [], "expert": []} for k in keys}
    axes = []
    env = sim_robot.make(a.task)
    for seed in range(2000, 2000 + a.episodes):
        expert = env.make_expert(seed)
        ep = Episode(env, seed=seed, n_obs_steps=n_obs_steps)
        tick = 0
        while not ep.done:
            before = copy.deepcopy(expert)
            action = np.asarray(expert.act(ep.obs), dtype=float)
            if tick % a.every == 0 and (a.when is None or getattr(expert, a.when)):
                for k in keys:
                    jac[k]["policy"].append(policy_jacobian(first_row, ep.obs_stack(), k, coords[k], a.delta))
                    jac[k]["expert"].append(expert_jacobian(before, ep.obs, k, coords[k], a.delta, action))
                if a.lateral:
                    axes.append(expert.push_axis(ep.obs))
            tick += 1
            if ep.tick(action):
                break
    env.close()
    n = len(jac[keys[0]]["policy"])
    if n == 0:
        raise SystemExit(f"no state matched --when {a.when!r}")
    print(f"{name}, task {a.task}, {n} states" + (f" where expert.{a.when}" if a.when else ""))
    head = f"  {'key':10s} {'|J| expert':>11s} {'|J| policy':>11s} {'followed':>9s} {'unexpected':>11s}"
    print(head + (f" {'across: expert':>15s} {'policy':>7s}" if a.lateral else "") + "   (medians)")
    rows = []
    for k in keys:
        row = {
            "bundle": a.label or Path(a.bundle or a.regression).name,
            "task": a.task,
            "when": a.when or "",
            "states": n,
        }
        whole = len(coords[k]) == int(np.prod(obs_spec[k]["shape"]))
        row["key"] = k if whole else f"{k}{coords[k]}"
        row.update(summarise(np.asarray(jac[k]["expert"]), np.asarray(jac[k]["policy"])))
        if a.lateral:
            for who in ("expert", "policy"):
                row[f"{who}_across"] = float(np.median(across_gains(np.asarray(jac[k][who]), axes)))
        rows.append(row)
        fol = "-" if row["followed"] is None else f"{row['followed']:.2f}"
        print(f"  {row['key']:10s} {row['expert_gain']:11.2f} {row['policy_gain']:11.2f} {fol:>9s} ", end="")
        across = f" {row['expert_across']:15.2f} {row['policy_across']:7.2f}" if a.lateral else ""
        print(f"{row['unexpected_gain']:11.2f}{across}")
    if a.csv:
        kept = []
        if Path(a.csv).exists():  # a rerun of the same bundle and filter replaces its rows
            with open(a.csv, newline="") as f:
                kept = [
                    r for r in csv.DictReader(f) if (r["bundle"], r["when"]) != (rows[0]["bundle"], rows[0]["when"])
                ]
        write_csv_rows(kept + rows, a.csv)


def bundle_first_row(policy: OrtPolicy, samples: int):
    """(N, T, ...) observation stacks -> (N, action_dim) first executed rows, each the mean over ``samples`` noise
    seeds, the same seeds for every stack (so that a shift's effect is not sampling noise)."""
    b = policy.bundle

    def first_row(obs: dict[str, np.ndarray]) -> np.ndarray:
        n = len(next(iter(obs.values())))
        stacked = {k: np.repeat(v, samples, axis=0) for k, v in obs.items()}
        chunks = policy.predict(stacked, policy.noise(list(range(samples)) * n, b.default_steps), b.default_steps)
        rows = np.array([executed_rows(c, b.n_obs_steps, b.n_action_steps)[0] for c in chunks])
        return rows.reshape(n, samples, -1).mean(axis=1)

    return first_row


def add_regression_options(ap: argparse.ArgumentParser) -> None:
    ap.add_argument(
        "--regression-relative",
        metavar="KEY=REF:M",
        help="the regression also sees KEY's groups of M minus REF's first M, nearest first, / --regression-range",
    )
    ap.add_argument("--regression-range", type=float, default=0.03, help="scale of --regression-relative (m)")
    ap.add_argument(
        "--regression-target-relative-to",
        default="",
        metavar="KEY",
        help="fit the action minus KEY's newest observation (its first action_dim coordinates)",
    )


def regression_options(a: argparse.Namespace) -> dict:
    from training.train import parse_relative

    relative = None
    if a.regression_relative:
        ((key, (ref, m)),) = parse_relative([a.regression_relative], "--regression-relative").items()
        relative = (key, ref, m)
    return {
        "relative": relative,
        "relative_range": a.regression_range,
        "target_relative_to": a.regression_target_relative_to,
    }


def regression_first_row(
    demos: str,
    obs_spec: dict,
    n_obs_steps: int,
    epochs: int,
    relative: tuple[str, str, int] | None = None,
    relative_range: float = 0.03,
    target_relative_to: str = "",
):
    """A plain MLP fitted to the expert's action at each tick from the window of the last ``n_obs_steps``
    observations (clipped at the episode start, as a rollout pads), every low-dim key normalised to [-1, 1].

    The policy's representation options, for a regression: ``relative`` (key, reference, m) adds the key's groups
    minus the reference's, nearest first (``PolicyConfig.obs_relative_order`` "nearest"), divided by
    ``relative_range``; ``target_relative_to`` fits the action minus that key's newest first coordinates."""
    import torch

    from training.data import read_replay_buffer
    from training.model import limits_stats, relative_to

    keys = sorted(k for k, s in obs_spec.items() if not s["image"])
    data, ends = read_replay_buffer(demos, keys)
    starts = np.r_[0, ends[:-1]]
    ticks = np.arange(len(data["action"]))
    first = np.repeat(starts, np.diff(np.r_[0, ends]))
    window = np.maximum(ticks[:, None] - np.arange(n_obs_steps - 1, -1, -1), first[:, None])
    adim = data["action"].shape[1]

    def features(obs: dict[str, np.ndarray]) -> np.ndarray:  # obs: key -> (N, T, dim)
        parts = [obs[k].reshape(len(obs[k]), -1) for k in keys]
        if relative:
            k, ref, m = relative
            t = {q: torch.as_tensor(obs[q], dtype=torch.float64) for q in (k, ref)}
            rel = relative_to(t[k], t[ref], m, "nearest").numpy() / relative_range
            parts.append(rel.reshape(len(rel), -1))
        return np.concatenate(parts, axis=1)

    def reference(obs: dict[str, np.ndarray]) -> np.ndarray | float:
        return obs[target_relative_to][:, -1, :adim] if target_relative_to else 0.0

    window_obs = {k: data[k].reshape(len(ticks), -1)[window] for k in keys}
    x = features(window_obs)
    y = data["action"] - reference(window_obs)
    n_plain = sum(window_obs[k].shape[1] * window_obs[k].shape[2] for k in keys)
    xs, ys = limits_stats(x[:, :n_plain]), limits_stats(y)
    x_scale = np.r_[np.asarray(xs["scale"]), np.ones(x.shape[1] - n_plain)]
    x_offset = np.r_[np.asarray(xs["offset"]), np.zeros(x.shape[1] - n_plain)]
    xt = torch.tensor(x * x_scale + x_offset, dtype=torch.float32)
    yt = torch.tensor(y * np.asarray(ys["scale"]) + np.asarray(ys["offset"]), dtype=torch.float32)
    torch.manual_seed(0)
    width = 512
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], width),
        torch.nn.Mish(),
        torch.nn.Linear(width, width),
        torch.nn.Mish(),
        torch.nn.Linear(width, width),
        torch.nn.Mish(),
        torch.nn.Linear(width, yt.shape[1]),
    )
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    steps = epochs * -(-len(xt) // 256)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(epochs):
        for idx in torch.randperm(len(xt)).split(256):
            loss = torch.nn.functional.mse_loss(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    with torch.no_grad():
        err = (net(xt) - yt) / torch.tensor(ys["scale"])
    fit = f"training RMSE {float(err.square().mean().sqrt()) * 1e3:.2f} mm"

    def first_row(obs: dict[str, np.ndarray]) -> np.ndarray:
        n = len(next(iter(obs.values())))
        stack = {k: np.asarray(obs[k], dtype=np.float64).reshape(n, n_obs_steps, -1) for k in keys}
        with torch.no_grad():
            out = net(torch.tensor(features(stack) * x_scale + x_offset, dtype=torch.float32)).numpy()
        return (out - np.asarray(ys["offset"])) / np.asarray(ys["scale"]) + reference(stack)

    return first_row, fit


if __name__ == "__main__":
    main()
