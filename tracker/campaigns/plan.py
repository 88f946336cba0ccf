"""The grid of a campaign: its cells, and the canonical text that names a cell.

Shared by the sweep (which runs the cells) and the statistics (which group trials by
them), so neither imports the other.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Sequence


def grid(axes: Sequence) -> list[dict]:
    """The cells: every combination of axis values, first axis slowest.

    Args:
      axes: objects with ``key`` (a dotted scenario key) and ``values`` (a sequence).
    """
    keys = [a.key for a in axes]
    return [dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(a.values for a in axes))]


def cell_text(values: dict) -> str:
    """Canonical text of a cell: ``key=value`` sorted by key, values JSON-spelt."""
    return ";".join(f"{k}={json.dumps(values[k])}" for k in sorted(values))
