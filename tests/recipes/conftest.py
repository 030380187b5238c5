"""The recipes import their siblings (``train_inputs``, ``train_vla``) as a script does: from
the recipes folder on ``sys.path``, which Python puts there when it runs one. Tests load the
recipes by path, so they put it there too."""

from __future__ import annotations

import sys
from pathlib import Path

RECIPES = str(Path(__file__).resolve().parents[2] / "recipes")
if RECIPES not in sys.path:
    sys.path.insert(0, RECIPES)
