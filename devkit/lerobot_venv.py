"""The venv beside ours that holds LeRobot's own dataset loader (``devkit/lerobot_loader.py`` runs in it), which a
slow test reads what ``sim_robot.collect --format lerobot`` writes with.

    python -m devkit.lerobot_venv

``make test`` runs it before the suite, so the install is setup, as ``.venv`` is, and not a test's time. It
writes ``STATUS``: ``ready``, or why the install failed (the test then skips, saying so); either way it is not
tried again until ``make clean``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

VENV = Path(__file__).resolve().parents[1] / ".venv-lerobot"
STATUS = VENV / "install-status"
PYTHON = VENV / "bin/python"
#: LeRobot's standalone dataset package and what its loader imports; torch and torchvision from this machine's
#: disk (pip's local wheels), torchcodec for its video backend (torchvision 0.29 dropped the one `pyav` used)
PACKAGES = ["torch==2.14.1", "torchvision==0.29.1", "lerobot-dataset==0.4.4", "torchcodec==1.0.0"]
READY = "ready"


def install_failure() -> str | None:
    """Make the venv unless a status is on record; None when it is ready, else why it could not be installed."""
    if not STATUS.exists():
        try:
            subprocess.run([sys.executable, "-m", "venv", "--clear", str(VENV)], check=True, capture_output=True)
            pip = subprocess.run(
                [str(PYTHON), "-m", "pip", "install", "-q", *PACKAGES], capture_output=True, text=True, timeout=900
            )
            status = READY if pip.returncode == 0 else pip.stderr.strip()[-400:] or f"pip exit {pip.returncode}"
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as e:
            status = f"{e}"
        VENV.mkdir(exist_ok=True)
        STATUS.write_text(status)
    status = STATUS.read_text()
    return None if status == READY else status


if __name__ == "__main__":
    failure = install_failure()
    print(f"{VENV.name}: {'ready' if failure is None else 'not installed: ' + failure}")
