"""Does a trained policy's noise predictor still depend on its observation? DP, DP-AG with the paper's sum
reading of L_DP, and DP-AG with the mean reading, trained side by side (prints, asserts nothing).

    python -m bench.shuffle_sensitivity [--steps 200] [--csv results/ablations/shuffle_sensitivity.csv]

The tiny reaching data set of the tests (8 episodes), the test's network (SENSITIVITY_NET) and seed for each,
AdamW 1e-3, batch 32.
Sensitivity = RMS change of eps_theta when the batch's observations are permuted, relative to its RMS (0: the
network ignores the observation). The mean reading made the extra terms H x A times heavier and the U-Net learnt
to ignore the observation (the preset table in docs/training.md).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from devkit.datasets import REACHING_SPEC as SPEC
from devkit.datasets import write_reaching_zarr
from devkit.sensitivity import SENSITIVITY_NET, shuffle_sensitivity
from training import data as data_lib
from training.config import PolicyConfig
from training.model import DiffusionPolicy

VARIANTS = {
    "DP": {"algo": "dp"},
    "DP-AG sum (paper)": {"algo": "dpag"},
    "DP-AG mean": {"algo": "dpag", "dp_reduction": "mean"},
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--csv", help="also write variant x step sensitivities to this CSV")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    d, ends = data_lib.read_replay_buffer(str(write_reaching_zarr(Path(tempfile.mkdtemp()) / "r.zarr", 8)))
    ds = data_lib.SequenceDataset(d, ends, np.arange(len(ends)), list(SPEC), 16, 2, 8)
    held = ds.batch(np.random.default_rng(1).integers(0, len(ds), 64))
    steps = list(range(50, a.steps + 1, 50))
    print(f"{'variant':<20} " + " ".join(f"{'step ' + str(s):>9}" for s in steps))
    table = []
    for name, kw in VARIANTS.items():
        torch.manual_seed(0)
        cfg = PolicyConfig(obs_spec=SPEC, action_dim=2, **SENSITIVITY_NET, **kw)
        pol = DiffusionPolicy(cfg)
        pol.set_normalizer(data_lib.normalizer_stats(d, SPEC))
        opt = torch.optim.AdamW(pol.parameters(), lr=1e-3)
        rng = np.random.default_rng(0)
        row = []
        for step in range(1, a.steps + 1):
            loss, _ = pol(ds.batch(rng.integers(0, len(ds), 32)))
            opt.zero_grad()
            loss.backward()
            opt.step()
            if step % 50 == 0:
                pol.eval()
                row.append(shuffle_sensitivity(pol, held))
                pol.train()
        print(f"{name:<20} " + " ".join(f"{v:>9.3f}" for v in row), flush=True)
        table.append([name] + [f"{v:.4f}" for v in row])
    if a.csv:
        with open(a.csv, "w", newline="") as f:
            csv.writer(f).writerows([["variant"] + [f"step {s}" for s in steps], *table])
    return 0


if __name__ == "__main__":
    sys.exit(main())
