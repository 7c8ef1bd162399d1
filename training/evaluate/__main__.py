"""``python -m training.evaluate``: see the package docstring."""

import sys

from training.evaluate.workspace import main

sys.exit(main())
