"""Strict JSON for cgsim's output files: no bare NaN / Infinity, numpy values as Python ones."""

import json
import math
from pathlib import Path

import numpy as np

from cgsim import jsonio


def test_non_finite_numbers_become_null_and_the_text_is_valid_json():
    obj = {"ate": float("nan"), "inf": np.float64(np.inf), "ok": np.float32(1.5), "n": np.int64(3),
           "arr": np.array([1.0, np.nan]), "nested": [{"x": -math.inf}, (1, 2)], "p": Path("/a/b"),
           "flag": np.bool_(True), 4: "int key"}
    text = jsonio.dumps(obj)
    assert "NaN" not in text and "Infinity" not in text

    def strict_constant(name):
        raise AssertionError(f"non-JSON constant {name}")

    back = json.loads(text, parse_constant=strict_constant)
    assert back == {"ate": None, "inf": None, "ok": 1.5, "n": 3, "arr": [1.0, None],
                    "nested": [{"x": None}, [1, 2]], "p": "/a/b", "flag": True, "4": "int key"}
