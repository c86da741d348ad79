"""How names are compared: class names (`normalize_name`) and sibling group names (`group_key`).

This module imports nothing of treegen, so the class-list parser and the tree model can both use it.
"""

from __future__ import annotations

import re
import unicodedata

_SEPARATOR_RUNS = re.compile(r"[\s_\-]+")


def normalize_name(name: str) -> str:
    """Canonical spelling for comparing names: NFKC, casefolded, runs of whitespace/`_`/`-` -> one space.

    "Base_Cabinet", "base-cabinet " and "base  cabinet" all normalise to "base cabinet".
    """
    folded = unicodedata.normalize("NFKC", name).casefold()
    return _SEPARATOR_RUNS.sub(" ", folded).strip()


def group_key(name: str) -> str:
    """What must differ between sibling group names: case, whitespace, `_` and `-` are ignored altogether.

    "BigItems", "Big_Items", "big items" and "big-items" are one group name. (Class names keep their word
    breaks, `normalize_name`: ScanNet has both "step stool" and "stepstool".)
    """
    return normalize_name(name).replace(" ", "")
