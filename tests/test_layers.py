"""The import contracts of ``make lint`` (``[tool.importlinter]`` in pyproject.toml) hold on
the code, and break on each kind of import they forbid.

Each case copies ``app/`` into a temporary folder, plants one import in the copy and runs
``lint-imports`` with the project's own contracts on it: the contracts that ``make lint``
checks are the ones shown to fail.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

LAYERS = "Each layer imports only the layers below it (docs/architecture.md)"
ACYCLIC = "No import circles between the modules or packages of any package of app"
CORE = "app.core imports numpy, scipy and itself only"
STORAGE = "app.storage imports the core, the importers, records and resources only"
AGENT = "The room agent is an HTTP client: it never touches the database"
CONTRACTS = (LAYERS, ACYCLIC, CORE, STORAGE, AGENT)


def _lint(tree: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-logo", "--no-cache", str(ROOT / "pyproject.toml")],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture()
def tree(tmp_path: Path) -> Path:
    shutil.copytree(ROOT / "app", tmp_path / "app", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def _plant(tree: Path, module: str, code: str) -> None:
    path = tree / (module.replace(".", "/") + ".py")
    path.write_text(path.read_text(encoding="utf-8") + "\n" + code + "\n", encoding="utf-8")


def _verdicts(out: str) -> dict[str, str]:
    return {c: ("KEPT" if f"{c} KEPT" in out else "BROKEN") for c in CONTRACTS if c in out}


def test_the_code_keeps_every_contract(tree: Path) -> None:
    r = _lint(tree)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _verdicts(r.stdout) == dict.fromkeys(CONTRACTS, "KEPT"), r.stdout


@pytest.mark.parametrize(
    ("module", "code", "broken", "names"),
    [
        pytest.param(
            "app.core.vocab",
            "from app.storage import models as _planted  # noqa",
            {LAYERS, ACYCLIC, CORE, AGENT},  # and through storage, SQLAlchemy
            "app.core.vocab -> app.storage.models",
            id="core-imports-storage",
        ),
        pytest.param(
            "app.core.transforms",
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pydantic  # noqa",
            {CORE},
            "app.core.transforms -> pydantic",
            id="core-imports-pydantic-for-mypy",
        ),
        pytest.param(
            "app.core.transforms",
            "from app.core import evaluation as _planted  # noqa",
            {ACYCLIC},
            ".transforms -> .evaluation",
            id="a-circle-in-the-core",
        ),
        pytest.param(
            "app.storage.repository.reviews",
            "from app.reports import pdf as _planted  # noqa",
            {STORAGE},
            "app.storage.repository.reviews -> app.reports.pdf",
            id="storage-imports-reports",
        ),
        pytest.param(
            "app.agent.journal",
            "from app.storage import engine as _planted  # noqa",
            {AGENT},
            "app.storage.engine -> sqlalchemy",
            id="agent-reaches-the-database",
        ),
        pytest.param(
            "app.hardware.runner",
            "from app.jobs import worker as _planted  # noqa",
            {LAYERS, ACYCLIC, AGENT},
            "app.hardware.runner -> app.jobs.worker",
            id="hardware-imports-jobs",
        ),
    ],
)
def test_a_forbidden_import_breaks_its_contract(
    tree: Path, module: str, code: str, broken: set[str], names: str
) -> None:
    _plant(tree, module, code)
    r = _lint(tree)
    assert r.returncode == 1, r.stdout + r.stderr
    verdicts = _verdicts(r.stdout)
    assert {c for c, v in verdicts.items() if v == "BROKEN"} == broken, r.stdout
    assert names in r.stdout, r.stdout
