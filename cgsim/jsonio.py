"""Strict JSON for the files cgsim writes (metrics.json, run.json): no bare NaN.

Python's json module writes ``NaN`` and ``Infinity``, which are not JSON: JavaScript's
``JSON.parse``, Go, Rust's serde and most dashboards refuse the whole file. A number that
cannot be computed (an ATE with no ground truth, a pair that was not merged) is written as
``null`` instead, as pairs.json already did. Reading such a file back gives None where the
writing process held NaN; cgsim's own readers treat both as "not available".
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["strict", "dumps"]


def strict(obj: Any) -> Any:
    """``obj`` with every non-finite float as None, numpy scalars and arrays as Python values,
    paths as strings, and anything else JSON cannot hold as its ``str``."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, bool):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, dict):
        return {str(k): strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


def dumps(obj: Any, **kw) -> str:
    """``json.dumps`` of :func:`strict` (``obj``): always valid JSON."""
    return json.dumps(strict(obj), allow_nan=False, **kw)
