"""The README's "Python API" block runs as written (it is what a new user copies first)."""

import re
import warnings
from pathlib import Path

import pytest

pytest.importorskip("pettingzoo")


def test_readme_python_api_block_runs():
    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = text[text.index("## Python API"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # e.g. render() without a render_mode
        exec(compile(code, "README.md", "exec"), scope)
    assert scope["image"].shape == (120, 320, 3)
    scope["env"].close()
