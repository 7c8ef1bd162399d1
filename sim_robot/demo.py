"""The whole product in one command (`make demo`): serve the embedded default bundle, drive the simulated UR5
through it over HTTP and over Zenoh, print both tables, stop the server. ``--task pusht`` drives gym-pusht through
the embedded Push-T policy instead.

    python -m sim_robot.demo [--episodes 3] [--task TASK] [--models-dir DIR]

The server is a real `uvicorn server.app:app` subprocess on 127.0.0.1 (HTTP on a free port, Zenoh peer on
tcp/127.0.0.1:<another free port>, multicast scouting off); the robot side is `python -m sim_robot.run`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from client import PolicyClient
from server.launch import LocalServer
from sim_robot import ledger
from sim_robot import run as run_cli

DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "server" / "default_models"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=3, help="episodes per transport")
    p.add_argument(
        "--task",
        default=None,
        help="default: the task the default model was trained on; another task runs the served model trained on it "
        "(--task pusht: the embedded Push-T policy)",
    )
    p.add_argument("--models-dir", type=Path, default=Path(os.environ.get("DPAG_MODELS_DIR", DEFAULT_MODELS)))
    p.add_argument(
        "--seed",
        type=int,
        default=1000,
        help="first episode seed (the embedded model's demonstrations used seeds below 1000)",
    )
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dpag-demo-") as tmp:
        # a demo is not a scoring of record: its runs go to a ledger of its own (sim_robot.ledger)
        os.environ.setdefault(ledger.LEDGER_ENV, str(Path(tmp) / "ledger.csv"))
        print(f"starting uvicorn server.app:app on {a.models_dir} (HTTP + Zenoh on 127.0.0.1) ...", flush=True)
        server = LocalServer(a.models_dir, Path(tmp)).start()
        try:
            server.wait_ready()
            info = PolicyClient(server.url, timeout_s=5.0)
            try:
                listing = info.info()
            finally:
                info.close()
            models = listing["models"]
            default = next(m for m in models if m["name"] == listing["default_model"])
            trained_on = {m["name"]: m.get("training", {}).get("task") for m in models}
            task = a.task or trained_on[default["name"]]
            # the model that learned the task (the default when it did): --task pusht serves the Push-T bundle
            model = next((n for n, t in trained_on.items() if t == task and n == default["name"]), None)
            model = model or next((n for n, t in trained_on.items() if t == task), default["name"])
            print(
                f"server ready at {server.url}, Zenoh at {server.zenoh_endpoint}; serving "
                f"{', '.join(m['name'] + '/' + m['version'] for m in models)}; task {task} with model {model}\n",
                flush=True,
            )
            rc, wins = 0, {}
            for transport in ("http", "zenoh"):
                print(
                    f"=== {transport.upper()}: {a.episodes} closed-loop UR5 episodes (held-out seeds "
                    f"{a.seed}..{a.seed + a.episodes - 1}) ===",
                    flush=True,
                )
                out = Path(tmp) / f"{transport}.json"
                rc |= run_cli.main(
                    [
                        "--server",
                        server.url,
                        "--transport",
                        transport,
                        "--task",
                        task,
                        "--model",
                        model,
                        "--episodes",
                        str(a.episodes),
                        "--seed",
                        str(a.seed),
                        "--zenoh-connect",
                        server.zenoh_endpoint,
                        "--json",
                        str(out),
                    ]
                )
                if out.exists():
                    wins[transport] = sum(bool(e["success"]) for e in json.loads(out.read_text())["episodes"])
                print(flush=True)
            print("success: " + ", ".join(f"{t.upper()} {w}/{a.episodes}" for t, w in wins.items()), flush=True)
            return rc
        finally:
            server.stop()
            print(f"server stopped (exit code {server.proc.returncode})")


if __name__ == "__main__":
    sys.exit(main())
