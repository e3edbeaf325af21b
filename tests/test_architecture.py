"""The layer contract (import-linter, pyproject.toml) holds, and it fails when a service imports another."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINT = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([LINT, "--config", str(root / "pyproject.toml")], cwd=root, env=env,
                          capture_output=True, text=True, timeout=120)


def _copy(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    for name in ("shared", "services"):
        shutil.copytree(REPO / name, root / name, ignore=shutil.ignore_patterns("__pycache__", "*.pt"))
    shutil.copy(REPO / "pyproject.toml", root / "pyproject.toml")
    return root


def test_the_layer_contract_is_kept():
    result = _lint(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.parametrize(("importer", "imported"), [
    ("services/pedestrians/core.py", "services.sim.core"),        # a service importing another
    ("services/sim/node.py", "services.stack.inprocess"),         # a service importing orchestration
    ("shared/planning.py", "services.local_planner.registry"),    # shared importing a service
])
def test_the_contract_fails_when_a_layer_is_crossed(tmp_path, importer, imported):
    root = _copy(tmp_path)
    path = root / importer
    source = path.read_text(encoding="utf-8")
    marker = "from __future__ import annotations\n"
    assert marker in source
    path.write_text(source.replace(marker, f"{marker}\nimport {imported}  # crossing\n", 1), encoding="utf-8")
    result = _lint(root)
    assert result.returncode != 0
    assert imported in result.stdout and "BROKEN" in result.stdout.upper()


def test_docstrings_cite_only_what_the_repository_holds():
    """No references a reader of the repository cannot follow (issue numbers, an outside design note)."""
    pattern = re.compile(r"\bissue \d+|\bthe DESIGN\b|\bDESIGN\b")
    offenders = [f"{path.relative_to(REPO)}:{n}" for folder in ("shared", "services", "tests")
                 for path in sorted((REPO / folder).rglob("*.py")) if path != Path(__file__).resolve()
                 for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
                 if pattern.search(line)]
    assert offenders == []


def test_every_error_class_is_a_socnav_error():
    """Callers can catch everything socnav raises on purpose with one except clause."""
    import importlib
    import inspect
    import pkgutil

    from shared.errors import SocnavError

    errors = {}
    for package in ("shared", "services"):
        root = importlib.import_module(package)
        for info in pkgutil.walk_packages(root.__path__, f"{package}."):
            module = importlib.import_module(info.name)
            for name, value in vars(module).items():
                if inspect.isclass(value) and issubclass(value, BaseException) and value.__module__ == info.name:
                    errors[f"{info.name}.{name}"] = value
    assert len(errors) >= 5
    assert {name for name, cls in errors.items() if not issubclass(cls, SocnavError)} == set()
