"""The scripts' shared helpers, from ``devkit.servers`` (``python bench/NAME.py`` puts bench/ first on the path)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from devkit.servers import default_bundle_dir, request_obs, serving  # noqa: E402, F401
