"""Package boundaries: what each package exports and what it may import."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest


@pytest.mark.parametrize("name", ["odeplan", "controllers", "sims"])
def test_every_name_in_all_exists(name):
    module = importlib.import_module(name)
    missing = [n for n in module.__all__ if not hasattr(module, n)]
    assert not missing


def _modules_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return set(out.split())


def test_controllers_import_no_torch_and_no_other_project_package():
    loaded = _modules_after("import controllers")
    assert not {"torch", "odeplan", "sims"} & loaded


def test_odeplan_and_its_cli_import_neither_sims_nor_controllers_at_import_time():
    loaded = _modules_after("import odeplan, odeplan.cli")
    assert not {"sims", "controllers"} & loaded


def test_importing_odeplan_loads_no_torch_until_a_model_is_asked_for():
    assert "torch" not in _modules_after("import odeplan, odeplan.cli")
    assert "torch" in _modules_after("import odeplan; odeplan.Planner")


def test_odeplan_all_lists_every_lazily_exported_name():
    import odeplan

    assert set(odeplan._PUBLIC) <= set(odeplan.__all__)
