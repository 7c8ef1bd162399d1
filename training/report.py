"""Every results figure in the README and docs/, generated from the per-episode CSVs under results/.

    python -m training.report           # rewrite each figure between its markers
    python -m training.report --check   # exit 1 naming each figure whose text differs from what the CSVs give

A figure sits between ``<!--report:NAME-->`` and ``<!--/report:NAME-->`` in a markdown file (inline in a table
cell, or around a whole table); NAME is one of ``FIGURES``, and its function reads the CSVs it names. Intervals
follow one standard (training.evaluate.stats): Wilson for a rate, the exact paired bootstrap for paired 0/1
episodes (100,000 resamples for a score), and over training seeds the paired t over seeds as the headline with
the bootstrap over seeds and episodes beside it.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from training.evaluate.stats import (
    bootstrap_difference,
    bootstrap_over_seeds_and_episodes,
    paired_t_interval,
    wilson_interval,
)
from training.paired import column, read_episodes
from training.paired import pair as paired_pair

REPO = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/results.md", "docs/training.md")
MARKER = re.compile(r"<!--report:(?P<name>[\w.-]+)-->(?P<body>.*?)<!--/report:(?P=name)-->", re.S)

Figure = Callable[[Path], str]
FIGURES: dict[str, Figure] = {}


def figure(name: str) -> Callable[[Figure], Figure]:
    def register(fn: Figure) -> Figure:
        FIGURES[name] = fn
        return fn

    return register


# ---------------------------------------------------------------------------------------------- reading CSVs
def episodes(root: Path, rel: str) -> dict[str, dict[int, dict]]:
    """The per-episode CSV ``root/rel`` as label -> episode seed -> row (training.paired.read_episodes)."""
    path = root / rel
    if not path.exists():
        raise FileNotFoundError(f"{rel}: the figure's per-episode CSV is missing")
    return read_episodes(path)


def pair(table: dict[str, dict[int, dict]], a: str, b: str, key: str = "success") -> tuple[np.ndarray, np.ndarray]:
    """Labels a and b's ``key`` on the episode seeds both ran, in seed order."""
    return paired_pair(table, a, b, key)[:2]


def rate(x: np.ndarray) -> str:
    lo, hi = wilson_interval(int(x.sum()), len(x))
    return f"{100 * x.mean():.0f} [{lo:.0f}, {hi:.0f}]"


def signed(v: float, digits: int = 0) -> str:
    return f"{v:+.{digits}f}" if round(v, digits) != 0 else f"{0:.{digits}f}"


def paired(xa: np.ndarray, xb: np.ndarray, digits: int = 0) -> str:
    """b - a in points (x 100) with its paired bootstrap interval."""
    lo, hi = bootstrap_difference(xa, xb)
    return f"{signed(100 * (xb - xa).mean(), digits)} [{signed(lo, digits)}, {signed(hi, digits)}]"


def over_seeds(pairs: list[tuple[np.ndarray, np.ndarray]], digits: int = 1) -> tuple[str, str, str]:
    """The mean difference over training seeds, its paired-t interval, and the bootstrap over seeds and episodes."""
    mean, t_lo, t_hi = paired_t_interval([100 * (b - a).mean() for a, b in pairs])
    b_lo, b_hi = bootstrap_over_seeds_and_episodes(pairs)
    t_ci = f"[{signed(t_lo, digits)}, {signed(t_hi, digits)}]" if len(pairs) > 1 else "(one training seed: none)"
    return signed(mean, digits), t_ci, f"[{signed(b_lo, digits)}, {signed(b_hi, digits)}]"


def markdown(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    align = align or "|".join("---" for _ in header)
    lines = ["| " + " | ".join(header) + " |", "|" + align + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n" + "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- figures
IMAGE_PAIRS = "results/image/dp_vs_dpag_episodes.csv"
IMAGE_SEEDS = (0, 1, 2)


def image_pairs(root: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    table = episodes(root, IMAGE_PAIRS)
    return [pair(table, f"dp_s{k}", f"dpag_s{k}") for k in IMAGE_SEEDS]


@figure("image_dp_vs_dpag")
def image_dp_vs_dpag(root: Path) -> str:
    pairs = image_pairs(root)
    rows = [
        [str(k), f"{100 * a.mean():.0f}", f"{100 * b.mean():.0f}", paired(a, b)]
        for k, (a, b) in zip(IMAGE_SEEDS, pairs)
    ]
    mean, t_ci, b_ci = over_seeds(pairs)
    dp = np.mean([100 * a.mean() for a, _ in pairs])
    dpag = np.mean([100 * b.mean() for _, b in pairs])
    both = f"**{mean}** {t_ci} (paired t over seeds); {b_ci} (bootstrap over seeds and episodes)"
    rows.append(["mean", f"{dp:.1f}", f"{dpag:.1f}", both])
    header = ["training seed", "success DP %", "success DP-AG %", "DP-AG - DP, points [95% CI]"]
    return markdown(header, rows, "---:|---:|---:|---")


@figure("image_dp_vs_dpag_headline")
def image_dp_vs_dpag_headline(root: Path) -> str:
    pairs = image_pairs(root)
    mean, t_ci, b_ci = over_seeds(pairs)
    per_seed = ", ".join(signed(100 * (b - a).mean()) for a, b in pairs)
    return f"**{mean} points** {t_ci} (paired t over 3 training seeds), {b_ci} (bootstrap); per seed {per_seed}"


@figure("jpeg_vs_raw")
def jpeg_vs_raw(root: Path) -> str:
    a, b = pair(episodes(root, "results/image/peg_in_hole_rgb_episodes.csv"), "dp", "dp_jpeg90")
    return f"{paired(a, b, 1)} points"


# The progressive-distillation table: (episodes CSV, label, policy, sampler, label of the teacher at those steps)
FEW_STEP_ROWS = [
    ("peg_in_hole", "teacher_ddim16", "low-dim peg_in_hole DP (teacher)", "DDIM-16", None),
    ("peg_in_hole", "teacher_ddim8", "", "DDIM-8", None),
    ("peg_in_hole", "teacher_ddim4", "", "DDIM-4", None),
    ("peg_in_hole", "teacher_ddim2", "", "DDIM-2", None),
    ("peg_in_hole", "teacher_ddim1", "", "DDIM-1", None),
    ("peg_in_hole", "student_pd8", "progressive student, stage 1 (8 steps)", "8 steps", "teacher_ddim8"),
    ("peg_in_hole", "student_pd8_4", "", "4 steps", "teacher_ddim4"),
    ("peg_in_hole", "student_pd4", "stage 2 (4 steps)", "4 steps", "teacher_ddim4"),
    ("peg_in_hole", "student_pd4_2", "", "2 steps", "teacher_ddim2"),
    ("peg_in_hole", "student_pd2", "stage 3 (2 steps)", "2 steps", "teacher_ddim2"),
    ("peg_in_hole", "student_pd2_1", "", "1 step", "teacher_ddim1"),
    ("peg_in_hole", "student_pd4_90ep", "stage 2 (4 steps), 90 epochs a stage", "4 steps", "teacher_ddim4"),
    ("peg_in_hole", "student_pd4_90ep_2", "", "2 steps", "teacher_ddim2"),
    ("peg_in_hole", "student_pd2_90ep", "stage 3 (2 steps), 90 epochs a stage", "2 steps", "teacher_ddim2"),
    ("peg_in_hole", "student_pd2_90ep_1", "", "1 step", "teacher_ddim1"),
    ("candy_push", "teacher_ddim16", "low-dim candy_push DP, 2 rows a chunk (teacher)", "DDIM-16", None),
    ("candy_push", "teacher_ddim4", "", "DDIM-4", None),
    ("candy_push", "teacher_ddim2", "", "DDIM-2", None),
    ("candy_push", "student_pd4", "progressive student, stage 2 (4 steps)", "4 steps", "teacher_ddim4"),
    ("candy_push", "student_pd4_2", "", "2 steps", "teacher_ddim2"),
]


@figure("few_step_progressive")
def few_step_progressive(root: Path) -> str:
    tables = {t: episodes(root, f"results/few_step/{t}_episodes.csv") for t in ("peg_in_hole", "candy_push")}
    rows = []
    for task, label, policy, sampler, same_steps in FEW_STEP_ROWS:
        t = tables[task]
        x = column(t[label], sorted(t[label]), "success")
        vs16 = "" if label == "teacher_ddim16" else paired(*pair(t, "teacher_ddim16", label))
        vs_same = "" if same_steps is None else paired(*pair(t, same_steps, label))
        rows.append([policy, sampler, rate(x), vs16, vs_same])
    header = ["policy", "sampler", "success % [95% CI]", "paired vs DDIM-16 teacher", "paired vs the teacher"]
    return markdown(header, rows)


@figure("few_step_headline")
def few_step_headline(root: Path) -> str:
    peg = episodes(root, "results/few_step/peg_in_hole_episodes.csv")
    candy = episodes(root, "results/few_step/candy_push_episodes.csv")
    a, b = pair(peg, "teacher_ddim16", "student_pd2_90ep")
    c, d = pair(candy, "teacher_ddim16", "student_pd4_2")
    return (
        f"peg_in_hole 2-step student (90 epochs a stage) {100 * b.mean():.0f}% vs {100 * a.mean():.0f}%, paired "
        f"{paired(a, b)}; candy_push has no 2-step student: its 4-step student at 2 steps {100 * d.mean():.0f}% vs "
        f"{100 * c.mean():.0f}%, {paired(c, d)}"
    )


@figure("vjp_drift")
def vjp_drift(root: Path) -> str:
    """||gamma sigma VJP|| / ||h|| of the image DP-AG run, seed 0 (row k of metrics.csv: after epoch k + 1)."""
    with open(root / "results/ablations/peg_in_hole_rgb_dpag_paper_s0.metrics.csv", newline="") as f:
        ratio = [float(r["vjp_step_to_feature"]) for r in csv.DictReader(f)]
    last = ratio[-10:]
    return (
        f"{ratio[0]:.1f}x ||h|| after the first epoch, {ratio[19]:.1f}x by epoch 20, {ratio[39]:.1f}x by epoch 40 and "
        f"{ratio[-1]:.1f}x at epoch {len(ratio)}, within {min(last):.1f}-{max(last):.1f}x over the last 10 epochs"
    )


PUSHT_EXPERT = {"pusht": "results/pusht/expert_pusht.csv", "dynamic_pusht": "results/pusht/expert_dynamic_pusht.csv"}


@figure("pusht_expert")
def pusht_expert(root: Path) -> str:
    rows = []
    for task, rel in PUSHT_EXPERT.items():
        eps = episodes(root, rel)["expert"]
        seeds = sorted(eps)
        cov = column(eps, seeds, "coverage")
        ok = column(eps, seeds, "success")
        ttc = column(eps, seeds, "time_to_complete")
        rows.append(
            [
                task,
                f"{seeds[0]}-{seeds[-1]}",
                f"**{cov.mean():.3f}**",
                f"{cov.min():.3f}",
                rate(ok),
                f"{np.nanmean(ttc):.1f}",
                f"{column(eps, seeds, 'avg_jerk').mean():.0f}",
            ]
        )
    header = ["task", "seeds", "coverage score", "worst episode", "success % [95% CI]", "time to complete s", "jerk"]
    return markdown(header, rows)


PUSHT_FINAL = "results/pusht/pusht_kp_episodes.csv"
PUSHT_VALIDATION = "results/pusht/pusht_kp_validation_episodes.csv"
PUSHT_METHODS = {"dp": "DP", "dpag_paper": "DP-AG `paper`", "dpag_reference": "DP-AG `reference`"}
PAPER_KP = {"dp": "0.95", "dpag_paper": "0.99", "dpag_reference": "0.99"}  # the paper's Table 1, Push-T kp


def training_seeds(table: dict, method: str) -> list[int]:
    """The training seeds K of the labels ``<method>_sK`` a per-episode CSV holds."""
    found = [int(label.rpartition("_s")[2]) for label in table if label.rpartition("_s")[0] == method]
    if not found:
        raise KeyError(f"no episodes labelled {method}_s<K>")
    return sorted(found)


def seed_means(table: dict, method: str, key: str) -> list[float]:
    out = []
    for k in training_seeds(table, method):
        rows = table[f"{method}_s{k}"]
        v = column(rows, sorted(rows), key)
        out.append(float(np.nanmean(v)) if key != "time_to_complete" or np.isfinite(v).any() else float("nan"))
    return out


def ttc_text(means: list[float]) -> str:
    """The mean time to complete over the seeds that completed any episode ("-" when none did)."""
    done = [m for m in means if np.isfinite(m)]
    return f"{np.mean(done):.1f}" if done else "-"


@figure("pusht_kp_table")
def pusht_kp_table(root: Path) -> str:
    final, val = episodes(root, PUSHT_FINAL), episodes(root, PUSHT_VALIDATION)
    rows = []
    for m, name in PUSHT_METHODS.items():
        cov, ok = seed_means(final, m, "coverage"), seed_means(final, m, "success")
        rows.append(
            [
                name,
                PAPER_KP[m],
                f"**{np.mean(cov):.3f}** +- {np.std(cov, ddof=1):.3f} ({len(cov)} seeds)"
                if len(cov) > 1
                else f"**{cov[0]:.3f}** (1 seed)",
                " / ".join(f"{c:.3f}" for c in cov),
                f"{100 * np.mean(ok):.1f}",
                f"{np.mean(seed_means(final, m, 'avg_jerk')):.0f}",
                ttc_text(seed_means(final, m, "time_to_complete")),
                f"{np.mean(seed_means(val, m, 'coverage')):.3f}",
            ]
        )
    header = [
        "method",
        "paper (kp)",
        "coverage score, final seeds (mean +- sd over training seeds)",
        "per training seed",
        "success %",
        "avg jerk",
        "time to complete s",
        "validation coverage (1000-1099)",
    ]
    return markdown(header, rows)


def pusht_pairs(root: Path, method: str, key: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """training seed -> DP's and ``method``'s ``key`` on the final episodes, for each seed both ran."""
    final = episodes(root, PUSHT_FINAL)
    seeds = sorted(set(training_seeds(final, "dp")) & set(training_seeds(final, method)))
    return {k: pair(final, f"dp_s{k}", f"{method}_s{k}", key) for k in seeds}


@figure("pusht_kp_paired")
def pusht_kp_paired(root: Path) -> str:
    rows = []
    for m in ("dpag_paper", "dpag_reference"):
        for key, what in (("coverage", "coverage score"), ("success", "success")):
            pairs = pusht_pairs(root, m, key)
            per_seed = "; ".join(f"s{k}: {paired(a, b, 1)}" for k, (a, b) in pairs.items())
            mean, t_ci, b_ci = over_seeds(list(pairs.values()))
            rows.append([f"{PUSHT_METHODS[m]} - DP", what, per_seed, f"**{mean}** {t_ci}", b_ci])
    header = [
        "difference",
        "of",
        "per training seed [paired bootstrap over episodes]",
        "over seeds [paired t]",
        "[bootstrap over seeds and episodes]",
    ]
    return markdown(header, rows)


@figure("pusht_kp_headline")
def pusht_kp_headline(root: Path) -> str:
    final = episodes(root, PUSHT_FINAL)
    dp = np.mean(seed_means(final, "dp", "coverage"))
    paper = np.mean(seed_means(final, "dpag_paper", "coverage"))
    pairs = pusht_pairs(root, "dpag_paper", "coverage")
    mean, t_ci, _ = over_seeds(list(pairs.values()))
    n = len(pairs)
    return f"coverage score DP {dp:.3f}, DP-AG `paper` {paper:.3f}: **{mean} points** {t_ci} (paired t over {n} seeds)"


@figure("pusht_preset_choice")
def pusht_preset_choice(root: Path) -> str:
    val = episodes(root, PUSHT_VALIDATION)
    scores = {m: np.mean(seed_means(val, m, "coverage")) for m in ("dpag_paper", "dpag_reference")}
    best = max(scores, key=scores.get)
    return (
        f"on the validation seeds the `paper` preset scores {scores['dpag_paper']:.3f} and `reference` "
        f"{scores['dpag_reference']:.3f}, so the image runs would use **{best.removeprefix('dpag_')}**"
    )


PUSHT_ABLATION = "results/pusht/pusht_kp_ablation_episodes.csv"
ABLATIONS = {
    "static_sample": "`--static-latent sample` (Eq. 2: z_t = mu + sigma eps)",
    "posterior_action": "`--posterior-input feature_action` (Eq. 14: q(z~ \\| z_t, a^k))",
    "same_step": "`--contrastive-negatives same_step` (L_cont at one step k)",
}


@figure("pusht_ablation")
def pusht_ablation(root: Path) -> str:
    table = episodes(root, PUSHT_ABLATION)
    base = table["ablation_paper_e5"]
    cov = column(base, sorted(base), "coverage")
    rows = [["DP-AG `paper`, as shipped", f"{cov.mean():.3f}", rate(column(base, sorted(base), "success")), ""]]
    for name, what in ABLATIONS.items():
        label = f"ablation_{name}_e5"
        a, b = pair(table, "ablation_paper_e5", label, "coverage")
        rows.append(
            [what, f"{b.mean():.3f}", rate(column(table[label], sorted(table[label]), "success")), paired(a, b, 1)]
        )
    header = ["DP-AG `paper` with", "coverage score", "success % [95% CI]", "minus shipped, points [paired bootstrap]"]
    return markdown(header, rows)


def plot_pusht(root: Path) -> None:
    """results/pusht/pusht_kp.png (coverage per training seed and method) and pusht_kp_convergence.png (validation
    action MSE per epoch of every run), from the same CSVs as the figures."""
    from training.outputs import pyplot

    plt = pyplot()
    final = episodes(root, PUSHT_FINAL)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (m, name) in enumerate(PUSHT_METHODS.items()):
        seeds = training_seeds(final, m)
        ax.bar(np.array(seeds) + 0.27 * (i - 1), seed_means(final, m, "coverage"), 0.27, label=name.replace("`", ""))
        for k in seeds:
            with open(root / f"results/pusht/runs/{m}_s{k}.metrics.csv", newline="") as f:
                curve = [
                    (int(r["epoch"]) + 1, float(r["val_action_mse"])) for r in csv.DictReader(f) if r["val_action_mse"]
                ]
            bx.plot(*zip(*curve), color=f"C{i}", alpha=0.8, label=name.replace("`", "") if k == 0 else None)
    ax.set_xticks(training_seeds(final, "dp"), [f"seed {k}" for k in training_seeds(final, "dp")])
    ax.set_ylabel("coverage score, seeds 2050-2099")
    ax.set_ylim(0, 1)
    ax.legend()
    bx.set_xlabel("epoch")
    bx.set_ylabel("validation action MSE (sampled chunks)")
    bx.set_yscale("log")
    bx.legend()
    fig.suptitle("Push-T kp: DP against DP-AG (gym-pusht, scripted-expert demonstrations)")
    fig.tight_layout()
    fig.savefig(root / "results/pusht/pusht_kp.png", dpi=110)
    plt.close(fig)


@figure("pusht_expert_headline")
def pusht_expert_headline(root: Path) -> str:
    parts = []
    for task, rel in PUSHT_EXPERT.items():
        eps = episodes(root, rel)["expert"]
        cov = column(eps, sorted(eps), "coverage")
        parts.append(f"{task} {cov.mean():.3f} (success % {rate(column(eps, sorted(eps), 'success'))})")
    return "coverage score " + ", ".join(parts)


EMBEDDED_FINAL = "results/embedded/final_episodes.csv"


@figure("embedded_final")
def embedded_final(root: Path) -> str:
    """The embedded bundles scored once on the final seeds 2050-2099 (experiments/rescore_embedded.sh)."""
    table = episodes(root, EMBEDDED_FINAL)
    rows = []
    for model in ("peg_in_hole", "candy_push", "peg_in_hole_rgb"):
        eps = table[f"embedded_{model}"]
        seeds = sorted(eps)
        rows.append([f"`{model}`", f"{seeds[0]}-{seeds[-1]}", rate(column(eps, seeds, "success"))])
    return markdown(["embedded bundle", "seeds", "success % [95% CI]"], rows)


def embedded_final_one(model: str) -> Figure:
    def text(root: Path) -> str:
        eps = episodes(root, EMBEDDED_FINAL)[f"embedded_{model}"]
        return f"{rate(column(eps, sorted(eps), 'success'))} on 2050-2099"

    return text


for _model in ("peg_in_hole", "candy_push", "peg_in_hole_rgb"):
    figure(f"embedded_final_{_model}")(embedded_final_one(_model))


# ---------------------------------------------------------------------------------------------- the CLI
def render(text: str, root: Path) -> tuple[str, dict[str, str]]:
    """The markdown with every figure regenerated, and name -> the new text of each figure it holds."""
    made: dict[str, str] = {}

    def replace(m: re.Match) -> str:
        name = m["name"]
        if name not in FIGURES:
            raise KeyError(f"unknown figure {name!r}; figures are {sorted(FIGURES)}")
        made[name] = FIGURES[name](root)
        return f"<!--report:{name}-->{made[name]}<!--/report:{name}-->"

    return MARKER.sub(replace, text), made


def check(root: Path = REPO) -> list[str]:
    """'file: figure NAME differs from its CSVs' for each figure whose text is not what the CSVs give."""
    problems = []
    for rel in DOCS:
        text = (root / rel).read_text()
        new, _ = render(text, root)
        if new != text:
            old = [(m["name"], m["body"]) for m in MARKER.finditer(text)]
            fresh = [(m["name"], m["body"]) for m in MARKER.finditer(new)]
            differ = dict.fromkeys(n for (n, a), (_, b) in zip(fresh, old) if a != b)
            problems += [f"{rel}: figure {n} differs from its CSVs" for n in differ]
    return problems


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.report", description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 naming each figure that differs")
    p.add_argument("--root", type=Path, default=REPO, help="the checkout whose docs and results/ are read")
    args = p.parse_args(argv)
    if args.check:
        problems = check(args.root)
        for line in problems:
            print(line)
        print(f"{len(problems)} figure(s) differ from their CSVs" if problems else "every figure matches its CSVs")
        return 1 if problems else 0
    for rel in DOCS:
        path = args.root / rel
        new, made = render(path.read_text(), args.root)
        path.write_text(new)
        print(f"{rel}: {len(made)} figure(s) written" + (f" ({', '.join(sorted(made))})" if made else ""))
        if "pusht_kp_table" in made:
            plot_pusht(args.root)
            print("results/pusht/pusht_kp.png written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
