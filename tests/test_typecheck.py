"""mypy on the four packages, as configured in pyproject.toml's ``[tool.mypy]``.

The README's test command runs it, so a type error fails CI like a failing test. The
modules still exempt (``ignore_errors``) are listed there, each with its reason.

Cost: mypy keeps its cache in the checkout's ``.mypy_cache/`` (git-ignored). A cold run
(fresh checkout, as ``.ci/run`` after a clean clone) takes about 20 s on a 2-core
workstation; a warm one, with few files changed, a few seconds.
"""

from __future__ import annotations

import importlib.util
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.skipif(importlib.util.find_spec("mypy") is None,
                    reason="mypy is not installed (pip install '.[test]' installs it)")
def test_packages_typecheck():
    proc = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, "mypy found errors (pyproject.toml [tool.mypy]):\n" + out[-8000:]
    assert "Success: no issues found" in out, out[-2000:]


def test_the_configuration_names_the_packages():
    # the check must cover the four packages (an empty `packages` would pass trivially)
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]
    assert set(cfg["packages"]) == {"spider_deploy", "retarget", "hardware", "calibration"}
    ignored = [m for o in cfg.get("overrides", []) if o.get("ignore_errors") for m in o["module"]]
    # the hardware drivers and the file formats are checked, never exempt
    assert not [m for m in ignored if m.startswith(("hardware.allegro", "hardware.franka", "spider_deploy.formats"))]
