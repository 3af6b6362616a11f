"""Tiny helpers to write MJCF with ``xml.etree`` (no templates, no downloaded assets).

Numbers and vectors are formatted compactly and deterministically so that the same inputs give
byte-identical XML (which keeps seeded scenes reproducible and diffs readable).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable
from typing import Any

import numpy as np


def fmt(value: Any) -> str:
    """MJCF attribute text: floats with 12 significant digits (limits survive exactly), sequences space-separated."""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return "0" if v == 0.0 else f"{v:.12g}"
    if isinstance(value, (Iterable, np.ndarray)):
        return " ".join(fmt(v) for v in np.asarray(value, dtype=np.float64).ravel())
    raise TypeError(f"cannot format {value!r} as an MJCF attribute")


def sub(parent: ET.Element, tag: str, **attrs: Any) -> ET.Element:
    """Append a child element; ``None`` attributes are omitted, a trailing ``_`` is stripped (``class_``)."""
    clean = {k.rstrip("_"): fmt(v) for k, v in attrs.items() if v is not None}
    return ET.SubElement(parent, tag, clean)


def to_string(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode")


def rotz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (uses shared.geometry; kept here to avoid import cycles)."""
    from shared.geometry import matrix_to_quat

    return matrix_to_quat(np.asarray(R, dtype=np.float64))


def yaw_quat(theta: float) -> np.ndarray:
    return np.array([np.cos(theta / 2.0), 0.0, 0.0, np.sin(theta / 2.0)])
