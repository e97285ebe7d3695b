"""Load a study script (``scripts/NAME.py``) or an example file as a module: the tests' one way.

Each call executes the file afresh, so a test may monkeypatch the module it gets without
touching another test's copy.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"


def load_script(name: str | Path, module_name: str | None = None) -> ModuleType:
    """``scripts/<name>.py`` (or the ``.py`` file ``name`` points at) as a new module object."""
    path = Path(name) if str(name).endswith(".py") else SCRIPTS / f"{name}.py"
    spec = importlib.util.spec_from_file_location(module_name or f"{path.stem}_script", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path} as a module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
