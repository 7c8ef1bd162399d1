"""Closed-loop UR5 episodes against a policy server, through client.ActionChunker and a policy client.

    python -m sim_robot.run --server http://127.0.0.1:8000 --task candy_push --episodes 5 [--transport zenoh]
                            [--model NAME] [--render out.mp4] [--pace wall|sync] [--json OUT.json]

Time. With ``--pace wall`` (the default, ``sim_robot.rollout.run_wall_episode``) the loop runs at
``control_hz`` of wall-clock time, as a robot does: each tick asks the chunker for an action (never waiting longer
than part of a tick), steps the simulation by one control period (1 / control_hz of simulated time; a few ms of
compute), then sleeps to the next tick's deadline. Simulated time therefore advances 1:1 with wall time and
server latency costs ticks exactly as on a real robot: actions that went stale in flight are dropped, and a late
or unreachable server makes the arm hold its last target until fresh chunks come back. A tick whose work
overran its period is counted (``overruns``) and the schedule restarts from that moment (no burst of catch-up
ticks).
With ``--pace sync`` simulated time stops while a chunk is computed (Diffusion Policy's evaluation loop,
``sim_robot.rollout.run_episode``): the policy's quality without latency effects.

The model's metadata (obs spec, n_obs_steps, n_action_steps) comes from the server over HTTP
(``--server``) for either transport; with ``--transport zenoh`` predictions go over Zenoh
(``--zenoh-connect``, default ``tcp/127.0.0.1:7447``).

``--json OUT.json`` also writes the run machine-readably: ``{"model", "task", "pace", "transport", "args",
"episodes": [per-episode row + "metrics": the env's metrics + "ee_xy": the end-effector xy at every
control tick, reset included],
"summary", "latency"}`` (NaN written as null). ``--csv OUT.csv --label L`` adds the summary as one row (label,
task, model, pace, n_action_steps, seeds, then the summary's figures), replacing an earlier row labelled L.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

import sim_robot
from client import ActionChunker, LatencyStats, PolicyClient, PolicyError, ZenohPolicyClient
from client.chunker import FALLBACKS
from client.protocol import DEFAULT_ZENOH_ENDPOINT, DEFAULT_ZENOH_PREFIX, ModelInfo, ObsSpec
from sim_robot import ledger
from sim_robot.render import write_video
from sim_robot.rollout import LoopResult, run_episode, run_wall_episode


def check_spec(env_spec: dict, model_spec: dict[str, ObsSpec], action_dim_env: int, action_dim_model: int) -> None:
    """Raise ValueError naming every difference between what the env gives and what the model expects."""
    problems = []
    for k, s in model_spec.items():
        if k not in env_spec:
            problems.append(f"model needs obs {k!r}, the env has {sorted(env_spec)}")
        elif tuple(env_spec[k]["shape"]) != s.shape or env_spec[k]["dtype"] != s.dtype:
            problems.append(
                f"obs {k!r}: model expects {list(s.shape)} {s.dtype}, env gives "
                f"{env_spec[k]['shape']} {env_spec[k]['dtype']}"
            )
    if action_dim_env != action_dim_model:
        problems.append(f"action_dim: model {action_dim_model}, env {action_dim_env}")
    if problems:
        raise ValueError("model and task do not fit: " + "; ".join(problems))


def _pct(v, q):
    return float(np.percentile(v, q)) if len(v) else float("nan")


def format_rows(rows: list[dict]) -> str:
    cols = [
        ("episode", "{:d}"),
        ("seed", "{:d}"),
        ("success", "{}"),
        ("avg_jerk", "{:.3f}"),
        ("iou", "{:.3f}"),
        ("coverage", "{:.3f}"),
        ("time_to_complete", "{:.2f}"),
        ("ticks", "{:d}"),
        ("fresh_%", "{:.1f}"),
        ("holds", "{:d}"),
        ("stale_skipped", "{:d}"),
        ("overruns", "{:d}"),
        ("tick_p50_ms", "{:.1f}"),
        ("tick_p99_ms", "{:.1f}"),
        ("rtt_p50_ms", "{:.1f}"),
        ("rtt_p99_ms", "{:.1f}"),
        ("infer_p50_ms", "{:.1f}"),
        ("infer_p99_ms", "{:.1f}"),
    ]
    cols = [(c, f) for c, f in cols if any(c in r for r in rows)]
    cells = [[c for c, _ in cols]]
    for r in rows:
        line = []
        for c, f in cols:
            v = r.get(c)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                line.append("-")
            else:
                line.append(f.format(v))
        cells.append(line)
    widths = [max(len(c), 6) for c, _ in cols]  # fixed widths: rows printed one by one line up
    return "\n".join("  ".join(x.rjust(w) for x, w in zip(row, widths)) for row in cells)


def episode_row(
    i: int, seed: int, metrics: dict, loop: LoopResult | None = None, latency: dict | None = None
) -> dict[str, Any]:
    row = {
        "episode": i,
        "seed": seed,
        "success": bool(metrics["success"]),
        "avg_jerk": metrics.get("avg_jerk"),
        "iou": metrics.get("iou", float("nan")),
        "time_to_complete": metrics.get("time_to_complete"),
    }
    if "coverage" in metrics:  # Push-T's coverage score
        row["coverage"] = metrics["coverage"]
    if loop is not None:
        row.update(
            ticks=loop.ticks,
            overruns=loop.overruns,
            holds=loop.chunker["holds"],
            stale_skipped=loop.chunker["actions_dropped_stale"],
            **{
                "fresh_%": 100.0 * loop.chunker["fresh_fraction"],
                "tick_p50_ms": 1e3 * _pct(loop.tick_s, 50),
                "tick_p99_ms": 1e3 * _pct(loop.tick_s, 99),
            },
        )
    lat = latency if latency is not None else (loop.latency if loop is not None else {})
    if lat:
        row.update(
            rtt_p50_ms=lat["round_trip_ms"]["p50"],
            rtt_p99_ms=lat["round_trip_ms"]["p99"],
            infer_p50_ms=lat["inference_ms"]["p50"],
            infer_p99_ms=lat["inference_ms"]["p99"],
        )
    return row


def summary_row(rows: list[dict], latency: LatencyStats) -> dict:
    def mean(k: str) -> float:
        v = [r[k] for r in rows if r.get(k) is not None and not (isinstance(r[k], float) and math.isnan(r[k]))]
        return float(np.mean(v)) if v else float("nan")

    out = {
        "success_rate_%": 100.0 * mean("success"),
        "avg_jerk": mean("avg_jerk"),
        "iou": mean("iou"),
        "time_to_complete": mean("time_to_complete"),
    }
    if any("coverage" in r for r in rows):
        out["coverage"] = mean("coverage")
    s = latency.summary()
    out.update(
        rtt_p50_ms=s["round_trip_ms"]["p50"],
        rtt_p99_ms=s["round_trip_ms"]["p99"],
        infer_p50_ms=s["inference_ms"]["p50"],
        infer_p99_ms=s["inference_ms"]["p99"],
        server_p50_ms=s["server_ms"]["p50"],
        server_p99_ms=s["server_ms"]["p99"],
    )
    if any("fresh_%" in r for r in rows):
        out["fresh_%"] = mean("fresh_%")
        out["overruns"] = int(sum(r.get("overruns", 0) for r in rows))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_robot.run",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--server",
        default=None,
        help="the server's HTTP URL, e.g. http://127.0.0.1:8000 (not needed "
        "with --transport zenoh --model NAME: the model info comes over Zenoh)",
    )
    p.add_argument("--transport", choices=("http", "zenoh"), default="http")
    p.add_argument("--model", default=None, help="model name (default: the server's default model)")
    p.add_argument("--api-key", default=None)
    p.add_argument("--task", required=True, choices=sorted(sim_robot.TASKS))
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (then seed+1, ...)")
    p.add_argument("--render", default=None, metavar="OUT.mp4", help="write the episodes' scene camera video")
    p.add_argument("--pace", choices=("wall", "sync"), default="wall")
    p.add_argument("--control-hz", type=float, default=None, help="default: the task's (10 Hz)")
    p.add_argument("--time-limit", type=float, default=None, help="episode time limit in seconds (default: task's)")
    p.add_argument("--n-action-steps", type=int, default=None, help="default: the model's")
    p.add_argument("--prefetch-ticks", type=int, default=None, help="default: n_action_steps // 2; 0 = off")
    p.add_argument("--ensemble-m", type=float, default=None, help="ACT temporal ensembling weight (default off)")
    p.add_argument(
        "--inpaint",
        action="store_true",
        help="real-time chunking: send the actions still to run as prefix_actions (wall pace)",
    )
    p.add_argument(
        "--fallback",
        choices=FALLBACKS,
        default="hold",
        help="what the chunker commands when no chunk covers a tick (wall pace)",
    )
    p.add_argument(
        "--delay-ms", type=float, default=0.0, help="inject this much reply latency into every answer (wall pace)"
    )
    p.add_argument("--num-inference-steps", type=int, default=None)
    p.add_argument(
        "--jpeg-quality", type=int, default=None, metavar="Q", help="send camera frames as JPEG at quality Q (1-100)"
    )
    p.add_argument("--timeout-s", type=float, default=5.0)
    p.add_argument(
        "--failover",
        action="store_true",
        help="resend a request whose answer was lost to another replica (PolicyClient / ZenohPolicyClient failover)",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ZENOH_ENDPOINT})",
    )
    p.add_argument("--zenoh-prefix", default=DEFAULT_ZENOH_PREFIX)
    p.add_argument(
        "--json",
        default=None,
        metavar="OUT.json",
        help="also write per-episode metrics, each episode's end-effector xy path, summary and latency",
    )
    p.add_argument("--csv", default=None, metavar="OUT.csv", help="add the summary as one row of this CSV")
    p.add_argument("--label", default=None, help="the --csv row's label (default: the model's name)")
    p.add_argument(
        "--rescore",
        default=None,
        metavar="REASON",
        help="score a bundle on the final seeds again (the ledger refuses a second scoring without a reason, "
        "records this one with REASON, and the first scoring stays the one that counts)",
    )
    p.add_argument(
        "--episodes-csv", default=None, metavar="OUT.csv", help="add one row per episode under --label to this CSV"
    )
    return p


def write_summary_row(path: str, row: dict) -> None:
    """Add ``row`` to the CSV at ``path``, replacing a row with the same label (columns: the union, in order)."""
    write_labelled_rows(path, [row])


def labels_in(path: str) -> set[str]:
    """The labels a per-episode CSV holds (none when it does not exist)."""
    try:
        with open(path, newline="") as f:
            return {r["label"] for r in csv.DictReader(f)}
    except FileNotFoundError:
        return set()


def write_labelled_rows(path: str, new: list[dict]) -> None:
    """Add ``new`` (rows sharing one ``label``) to the CSV at ``path``, replacing that label's rows."""
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r["label"] != new[0]["label"]]
    except FileNotFoundError:
        rows = []
    rows += new
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(rows)


class PathRecorder:
    """The env, recording the end-effector xy (``ee_pos[:2]``) of every observation reset/step returns."""

    def __init__(self, env):
        self._env = env
        self.path: list[list[float]] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, *a: Any, **kw: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self._env.reset(*a, **kw)
        self.path = [self._xy(obs)]
        return obs, info

    def step(self, action: ArrayLike) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        out = self._env.step(action)
        self.path.append(self._xy(out[0]))
        return out

    @staticmethod
    def _xy(obs) -> list[float]:
        return [float(v) for v in np.asarray(obs["ee_pos"])[:2]] if "ee_pos" in obs else []


class ModelObservations:
    """The env, its observations cut to the keys the model takes: a robot sends what its policy reads, and the
    server refuses keys it does not know (an image policy on peg_in_hole reads no ``hole_est``)."""

    def __init__(self, env, keys):
        self._env = env
        self.keys = sorted(keys)

    def __getattr__(self, name):
        return getattr(self._env, name)

    @property
    def obs_spec(self) -> dict:
        return {k: s for k, s in self._env.obs_spec.items() if k in self.keys}

    def reset(self, *a: Any, **kw: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self._env.reset(*a, **kw)
        return self._cut(obs), info

    def step(self, action: ArrayLike) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, *rest = self._env.step(action)
        return (self._cut(obs), *rest)

    def _cut(self, obs: dict) -> dict:
        return {k: v for k, v in obs.items() if k in self.keys}


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    return v


class Refused(Exception):
    """A run that cannot start: the message says why; ``code`` is the exit status."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def connect(args: argparse.Namespace) -> tuple[Any, Any, ModelInfo, str]:
    """(the predict client, the HTTP client or None, the model's info, its manifest sha256). Over Zenoh with
    ``--model`` and no ``--server``, the info comes from ``<prefix>/models/<name>/info``: no HTTP at all."""

    def zenoh_client(name: str) -> ZenohPolicyClient:
        return ZenohPolicyClient(
            name,
            prefix=args.zenoh_prefix,
            timeout_s=args.timeout_s,
            connect=args.zenoh_connect or [DEFAULT_ZENOH_ENDPOINT],
            jpeg_quality=args.jpeg_quality,
            failover=args.failover,
        )

    try:
        if args.server is None:
            policy = zenoh_client(args.model)
            meta = policy.model_info()
            return policy, None, meta, ledger.served_manifest(policy.info(), meta.name)
        http = PolicyClient(
            args.server,
            model=args.model,
            api_key=args.api_key,
            timeout_s=args.timeout_s,
            jpeg_quality=args.jpeg_quality,
            failover=args.failover,
        )
        meta = http.model_info()
        policy = zenoh_client(meta.name) if args.transport == "zenoh" else http
        return policy, http, meta, ledger.served_manifest(http.info(), meta.name)
    except (PolicyError, ValueError) as e:
        raise Refused(f"cannot get the model's metadata from {args.server or 'Zenoh'}: {e}", 1) from None


def check_ledger(args: argparse.Namespace, manifest: str, seed_set: str, label: str) -> None:
    """Refused: a second scoring on the final set without ``--rescore``, or a rescore under the first's label."""
    try:
        ledger.check_scoring(manifest, seed_set, args.rescore)
    except ledger.LedgerRefusal as e:
        raise Refused(f"refused: {e}", 2) from None
    if args.rescore and args.episodes_csv and label in labels_in(args.episodes_csv):
        raise Refused(f"refused: a rescore needs a new --label; {args.episodes_csv} keeps {label!r}'s first scoring", 2)


def make_env(args: argparse.Namespace, meta: ModelInfo) -> Any:
    """The task's env, with the cameras the model reads, cut to the observation keys it takes."""
    images = [k for k, s in meta.obs_spec.items() if s.image]
    env_kw: dict[str, Any] = {}
    if args.control_hz is not None:
        env_kw["control_hz"] = args.control_hz
    if args.time_limit is not None:
        env_kw["time_limit"] = args.time_limit
    if images:
        env_kw["image_size"] = meta.obs_spec[images[0]].shape[0]
    env = sim_robot.make(args.task, images=bool(images), **env_kw)
    if args.json:
        env = PathRecorder(env)
    try:
        check_spec(env.obs_spec, meta.obs_spec, env.action_dim, meta.action_dim)
    except ValueError as e:
        env.close()
        raise Refused(str(e), 1) from None
    return ModelObservations(env, meta.obs_spec)


def run_episodes(args, env, policy, chunker, meta, n_act, kw, latency) -> tuple[list[dict], list, list]:
    """Every episode, its row printed as it ends: (rows, rendered frames, (path, metrics) per episode)."""
    rows, frames, paths = [], [], []
    for i in range(args.episodes):
        seed = args.seed + i
        if args.pace == "wall":
            loop = run_wall_episode(
                env, chunker, seed, record_frames=bool(args.render), latency=latency, policy_stats=policy.stats
            )
            rows.append(episode_row(i, seed, loop.metrics, loop))
            frames += loop.frames
            metrics = loop.metrics
        else:
            n0 = policy.stats.count
            metrics = run_episode(
                env,
                _KwPolicy(policy, kw),
                seed=seed,
                n_obs_steps=meta.n_obs_steps,
                n_action_steps=n_act,
                record_frames=bool(args.render),
            )
            new = policy.stats.timings()[-(policy.stats.count - n0) :]
            ep = LatencyStats(max(len(new), 1))
            for t in new:
                ep.record(t)
                latency.record(t)
            frames += metrics.pop("frames", [])
            rows.append(episode_row(i, seed, metrics, latency=ep.summary()))
        if args.json:
            paths.append((env.path, metrics))
        print(format_rows(rows[-1:]).splitlines()[-1] if i else format_rows(rows), flush=True)
    return rows, frames, paths


def write_outputs(args, meta, label, n_act, rows, frames, paths, latency, control_hz) -> None:
    """The summary and latency tables, then every file the flags ask for."""
    s = summary_row(rows, latency)
    print("summary: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in s.items()))
    print(latency.table(f"client latency over {len(latency)} requests ({args.transport}):"))
    if args.render:
        write_video(frames, args.render, control_hz)
        print(f"wrote {args.render} ({len(frames)} frames)")
    if args.csv:
        head = {
            "label": label,
            "task": args.task,
            "model": meta.name,
            "pace": args.pace,
            "n_action_steps": n_act,
            "seeds": f"{args.seed}-{args.seed + len(rows) - 1}",
            "successes": sum(bool(r["success"]) for r in rows),
            "episodes": len(rows),
        }
        write_summary_row(args.csv, {**head, **s})
        print(f"wrote a row of {args.csv}")
    if args.episodes_csv:
        write_labelled_rows(args.episodes_csv, [{"label": label, "task": args.task, **r} for r in rows])
        print(f"wrote {len(rows)} episode rows of {args.episodes_csv} (label {label})")
    if args.json:
        doc = {
            "model": meta.name,
            "task": args.task,
            "pace": args.pace,
            "transport": args.transport,
            "args": vars(args),
            "episodes": [{**r, "metrics": m, "ee_xy": p} for r, (p, m) in zip(rows, paths)],
            "summary": s,
            "latency": latency.summary(),
        }
        with open(args.json, "w") as f:
            json.dump(_jsonable(doc), f)
        print(f"wrote {args.json}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.jpeg_quality is not None and not 1 <= args.jpeg_quality <= 100:
        parser.error(f"--jpeg-quality must be in 1..100, got {args.jpeg_quality}")
    if args.episodes < 1:
        print("--episodes must be >= 1", file=sys.stderr)
        return 2
    if args.server is None and not (args.transport == "zenoh" and args.model is not None):
        print("--server is needed (or --transport zenoh with --model NAME)", file=sys.stderr)
        return 2
    try:
        policy, http, meta, manifest = connect(args)
    except Refused as e:
        print(e, file=sys.stderr)
        return e.code
    seed_set = ledger.seed_set_of(args.seed, args.episodes)
    label = args.label or meta.name
    try:
        check_ledger(args, manifest, seed_set, label)
        env = make_env(args, meta)
    except Refused as e:
        print(e, file=sys.stderr)
        for c in {id(policy): policy, id(http): http}.values():
            if c is not None:
                c.close()
        return e.code
    n_act = args.n_action_steps or meta.n_action_steps
    kw = {} if args.num_inference_steps is None else {"num_inference_steps": args.num_inference_steps}
    print(
        f"model {meta.name}: horizon {meta.horizon}, n_obs_steps {meta.n_obs_steps}, n_action_steps {n_act}; "
        f"task {args.task} at {env.control_hz:g} Hz, pace {args.pace}, transport {args.transport}",
        flush=True,
    )
    latency = LatencyStats(100_000)
    chunker = ActionChunker(
        DelayedReplies(policy, args.delay_ms / 1000.0) if args.delay_ms > 0 else policy,
        n_act,
        env.control_hz,
        n_obs_steps=meta.n_obs_steps,
        prefetch_ticks=args.prefetch_ticks,
        ensemble_m=args.ensemble_m,
        predict_kwargs=kw,
        inpaint=args.inpaint,
        fallback=args.fallback,
    )
    # recorded before the first episode: a scoring that stops part-way has still been seen
    where = ledger.record(
        {
            "manifest_sha256": manifest,
            "model": f"{meta.name}/{meta.version}",
            "task": args.task,
            "seed_set": seed_set,
            "seeds": f"{args.seed}-{args.seed + args.episodes - 1}",
            "episodes": args.episodes,
            "label": label,
            "rescore": args.rescore or "",
        }
    )
    try:
        rows, frames, paths = run_episodes(args, env, policy, chunker, meta, n_act, kw, latency)
    except PolicyError as e:
        print(f"episode failed: {e}", file=sys.stderr)
        return 1
    finally:
        chunker.close()
        policy.close()
        if http is not None and http is not policy:
            http.close()
        env.close()
    print(f"\nscoring recorded in {where} (seed set {seed_set})")
    write_outputs(args, meta, label, n_act, rows, frames, paths, latency, env.control_hz)
    return 0


class DelayedReplies:
    """A policy whose every answer is held back ``delay_s`` seconds (injected reply latency)."""

    def __init__(self, policy, delay_s: float):
        self.policy, self.delay_s = policy, delay_s

    @property
    def last_response(self) -> dict | None:
        return getattr(self.policy, "last_response", None)

    def predict(self, obs: dict[str, np.ndarray], **kw: Any) -> np.ndarray:
        out = self.policy.predict(obs, **kw)
        time.sleep(self.delay_s)
        return out


class _KwPolicy:
    """predict(obs) with fixed keyword arguments (num_inference_steps) for rollout.run_episode."""

    def __init__(self, policy, kw: dict):
        self.policy, self.kw = policy, kw

    def predict(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.policy.predict(obs, **self.kw)


if __name__ == "__main__":
    sys.exit(main())
