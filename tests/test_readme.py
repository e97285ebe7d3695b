"""The README's Python example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.mark.sim
@pytest.mark.slow
def test_readme_python_example_runs() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has no Python example"
    for code in blocks:
        scope: dict = {}
        exec(compile(code, str(README), "exec"), scope)
    rollout = scope["rollout"]
    assert rollout.batch_size[0] == 100
    assert scope["out"]["vla_action", "chunk"].shape == (1, 8, 4)
