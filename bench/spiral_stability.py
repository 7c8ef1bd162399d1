"""The VJP-Guided Flow's training, epoch by epoch, with and without gradient-norm clipping (spiral, paper protocol).

    python -m bench.spiral_stability [--epochs 30] [--seed 0] [--csv results/spiral/stability.csv]

Trains the VJP flow (constant diffusion, the paper protocol's data and optimiser) once per clipping setting, on
the same seed, and prints each epoch's last mini-batch training MSE and the held-out MSE against the clean
spirals (all 100 points, standardised units). Without clipping the loss spikes through the 99 unrolled steps.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from experiments.spiral import paper as sp
from training.outputs import write_csv_rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clip", type=float, nargs="+", default=[0.0, 1.0], help="gradient-norm clips (0: none)")
    p.add_argument("--csv", type=Path, default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    d_train, d_test, scale = sp.split(1000, 0)
    rows = []
    for clip in a.clip:
        torch.manual_seed(a.seed)
        model = sp.Flow(vjp=True)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        gen = torch.Generator().manual_seed(a.seed)
        for epoch in range(1, a.epochs + 1):
            loss = sp.train_epoch(model, opt, d_train, gen, 32, clip)
            test = sp.errors(model, d_test, scale["std"])["all_clean"]
            rows.append({"clip_grad_norm": clip, "epoch": epoch, "train_mse_last_batch": loss, "test_all_clean": test})
            print(f"clip {clip:>4}  epoch {epoch:>3}  train {loss:.4f}  held-out vs clean {test:.4f}", flush=True)
    print(f"\n{'epoch':>5}" + "".join(f"{'clip ' + str(c):>14}" for c in a.clip))
    for epoch in range(1, a.epochs + 1):
        cells = [r["test_all_clean"] for r in rows if r["epoch"] == epoch]
        print(f"{epoch:>5}" + "".join(f"{v:>14.4f}" for v in cells))
    if a.csv:
        write_csv_rows(rows, a.csv)
        print(f"wrote {a.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
