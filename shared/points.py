"""Image points in text, on Qwen3-VL's [0, 1000] scale: the one answer format of the pointing data.

The simulator's grounding exporter writes it, the trainer's pointer loss and ``egosteer eval-pointing``
read it back; keeping it here means none of them imports another service for a regex.
"""

from __future__ import annotations

import re

#: Qwen3-VL's plain point "(x, y)", x to the right and y down, both in [0, 1000].
POINT_RE = re.compile(r"\(\s*(\d+)\s*,\s*(\d+)\s*\)")


def format_point(x: int, y: int) -> str:
    return f"({x}, {y})"


def parse_point(text: str) -> tuple[int, int] | None:
    """The first "(x, y)" in a text, or None."""
    m = POINT_RE.search(text)
    return (int(m[1]), int(m[2])) if m else None


def point_cell(x: float, y: float, cols: int, rows: int) -> int:
    """Row-major index of the cell of a ``cols`` x ``rows`` grid over the image that holds point (x, y)."""
    c = min(max(int(x / 1000.0 * cols), 0), cols - 1)
    r = min(max(int(y / 1000.0 * rows), 0), rows - 1)
    return r * cols + c


def cell_centre(index: int, cols: int, rows: int) -> tuple[float, float]:
    """The [0, 1000] point at the centre of cell ``index`` (the inverse of :func:`point_cell`)."""
    r, c = divmod(int(index), cols)
    return (c + 0.5) * 1000.0 / cols, (r + 0.5) * 1000.0 / rows
