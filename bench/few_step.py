"""A distilled student against its teacher: bare chunk cost, side by side in one run (prints, asserts nothing).

    python -m bench.few_step TEACHER_BUNDLE STUDENT_BUNDLE [--student-steps 1 2 4] [--batches 1 8] [--rounds 5]
                             [--calls 40] [--csv OUT]

Both bundles load in `server.runtime.OrtPolicy` with 1 intra-op thread (the server's default on 2 cores). Per
batch size, one chunk (observation encoder + the whole sampler) is timed for the teacher at its default steps and
for the student at each ``--student-steps``; the cells are interleaved call by call over ``--rounds`` rounds of
``--calls`` calls, so the machine's state hits all of them alike. Printed: the median ms per call, and the
teacher's over each student cell.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from server.bundle import read_bundle
from server.runtime import OrtPolicy
from training.outputs import write_csv_rows


def observations(bundle, batch: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {}
    for k, s in bundle.obs_spec.items():
        shape = (batch, bundle.n_obs_steps, *s["shape"])
        if s["dtype"] == "uint8":
            obs[k] = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            scale, offset = bundle.obs_limits[k]
            u = rng.uniform(-1, 1, (batch, bundle.n_obs_steps, scale.size))
            obs[k] = ((u - offset) / scale).reshape(shape).astype(np.float32)
    return obs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.few_step", description=__doc__.split("\n\n")[0])
    p.add_argument("teacher", type=Path)
    p.add_argument("student", type=Path)
    p.add_argument("--student-steps", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--calls", type=int, default=40)
    p.add_argument("--csv", type=Path, default=None)
    a = p.parse_args(argv)
    teacher, student = read_bundle(a.teacher), read_bundle(a.student)
    if student.student is None:
        p.error(f"{a.student} is not a distilled student (its scheduler is {student.meta['scheduler']['type']})")
    policies = {"teacher": OrtPolicy(teacher, intra_op_threads=1), "student": OrtPolicy(student, intra_op_threads=1)}
    rows = []
    for b in a.batches:
        obs = observations(teacher, b, seed=b)
        cells = [("teacher", teacher.default_steps)] + [("student", n) for n in a.student_steps]
        noise = {c: policies[c[0]].noise(list(range(b)), c[1]) for c in cells}
        times: dict[tuple[str, int], list[float]] = {c: [] for c in cells}
        for c in cells:  # warm-up
            policies[c[0]].predict(obs, noise[c], c[1])
        for _ in range(a.rounds):
            for _ in range(a.calls):
                for c in cells:
                    t = time.perf_counter()
                    policies[c[0]].predict(obs, noise[c], c[1])
                    times[c].append(time.perf_counter() - t)
        base = statistics.median(times[cells[0]])
        for who, n in cells:
            med = statistics.median(times[(who, n)])
            kind = (
                student.meta["scheduler"]["type"]
                if who == "student"
                else "DDIM"
                if n < teacher.num_train_timesteps
                else "DDPM"
            )
            rows.append(
                {
                    "batch": b,
                    "model": who,
                    "sampler": f"{kind}-{n}",
                    "ms_per_chunk": 1e3 * med,
                    "teacher_over_this": base / med,
                }
            )
    print(
        f"teacher {teacher.name} ({teacher.default_steps} steps), student {student.name}; 1 ORT thread each, "
        f"{a.rounds} x {a.calls} interleaved calls per cell"
    )
    print(f"{'batch':>5} {'model':>8} {'sampler':>15} {'ms/chunk':>9} {'teacher / this':>15}")
    for r in rows:
        ratio = r["teacher_over_this"]
        print(f"{r['batch']:>5} {r['model']:>8} {r['sampler']:>15} {r['ms_per_chunk']:>9.2f} {ratio:>15.2f}")
    if a.csv:
        write_csv_rows(rows, a.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
