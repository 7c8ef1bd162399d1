"""The irregular-spiral experiment (DP-AG paper, Section 6.1): ``python -m experiments.spiral [--protocol paper]``.

``--protocol paper`` (the default) is experiments/spiral/paper.py, the paper's protocol; ``next-step`` is
experiments/spiral/next_step.py, the earlier one-step-ahead protocol.
"""

from __future__ import annotations

import argparse

import torch

from experiments.spiral import DEFAULT_SCHEDULE, SpiralRun, next_step, paper


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.spiral", description=__doc__.splitlines()[0])
    p.add_argument(
        "--protocol",
        choices=("paper", "next-step"),
        default="paper",
        help="paper: Chen et al.'s spirals, reconstruct + extrapolate, latent SDE (experiments.spiral.paper); "
        "next-step: this module's earlier one-step-ahead protocol",
    )
    defaults = DEFAULT_SCHEDULE
    p.add_argument("--seeds", type=int, default=defaults.seeds, help="number of training seeds (0..seeds-1)")
    p.add_argument("--epochs", type=int, default=defaults.epochs)
    p.add_argument("--out", default="outputs/spiral", help="directory for spiral.png and results.json")
    p.add_argument("--n-spirals", type=int, default=defaults.n_spirals)
    p.add_argument("--n-points", type=int, default=100)
    p.add_argument("--data-seed", type=int, default=defaults.data_seed)
    p.add_argument("--gamma", type=float, default=defaults.gamma, help="VJP strength")
    p.add_argument("--kl-weight", type=float, default=1.0, help="lambda_KL")
    p.add_argument(
        "--diffusion",
        choices=("constant", "state"),
        default="constant",
        help="paper protocol: the VJP flow's sigma, a learned constant per latent dimension or softplus(Linear(z))",
    )
    p.add_argument(
        "--clip-grad-norm", type=float, default=1.0, help="paper protocol: clip each step's gradient norm (0: off)"
    )
    p.add_argument("--lr", type=float, default=defaults.lr)
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="hide the tqdm bar")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    schedule = SpiralRun(
        a.seeds, a.epochs, a.n_spirals, a.data_seed, a.gamma, a.lr, a.batch_size, progress=not a.no_progress
    )
    if a.protocol == "paper":
        out = a.out if a.out != "outputs/spiral" else "results/spiral"
        return paper.run(schedule, out, diffusion=a.diffusion, clip_grad_norm=a.clip_grad_norm)
    results = next_step.run(schedule, a.out, n_points=a.n_points, kl_weight=a.kl_weight)
    print(results["table"])
    print(f"figure: {results['png']}")
    return results


if __name__ == "__main__":
    main()
