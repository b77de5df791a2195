"""The wheel is the product: built as a release is, installed into an empty venv outside the
checkout from the locked dependencies, and run from a directory that has no checkout.

Nothing here imports the checkout's code into the installed environment: every check runs
the installed ``trackqa`` in its own process, with a clean environment (no ``PYTHONPATH``)
and a working directory in a temporary folder.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import urllib.request
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from email.parser import Parser
from pathlib import Path

import pytest

from app import __version__
from tests.live_servers import demo_server

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

#: What the wheel must carry beside the code, as paths inside it.
REQUIRED_IN_WHEEL = (
    "app/_data/frontend/index.html",
    "app/_data/frontend/js/app.js",
    "app/_data/frontend/css/app.css",
    "app/_data/migrations/env.py",
    "app/_data/migrations/script.py.mako",
    "app/_data/plotly.js/plotly-basic.min.js",
    "app/_data/plotly.js/plotly-gl3d.min.js",
    "app/_data/plotly.js/LICENSE",
    "app/_data/examples/daily-quick/poses.csv",
    "app/_data/examples/daily-quick/frames.csv",
    f"trackqa-{__version__}.dist-info/licenses/LICENSE",
    f"trackqa-{__version__}.dist-info/licenses/vendor/plotly.js/LICENSE",
)


def _uv() -> str:
    beside = REPO / ".venv-tools" / "bin" / "uv"  # where the Makefile installs it
    found = os.environ.get("TRACKQA_UV") or (str(beside) if beside.exists() else shutil.which("uv"))
    if not found or not Path(found).exists():
        pytest.fail("uv is needed to build the wheel: run the tests with `make test`")
    return found


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None, timeout_s: float = 600):
    proc = subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )
    if proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stdout[-3000:]}{proc.stderr[-3000:]}"
        )
    return proc


@dataclass
class Installed:
    wheel: Path
    sdist: Path
    venv: Path
    workdir: Path
    env: dict[str, str]

    @property
    def trackqa(self) -> str:
        return str(self.venv / "bin" / "trackqa")

    @property
    def data_dir(self) -> Path:
        code = "import importlib.resources as r; print(r.files('app') / '_data')"
        out = _run([str(self.venv / "bin" / "python"), "-c", code], self.workdir, self.env)
        return Path(out.stdout.strip())

    def run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        if check:
            return _run([self.trackqa, *args], self.workdir, self.env)
        return subprocess.run(
            [self.trackqa, *args], cwd=self.workdir, env=self.env, capture_output=True,
            text=True, timeout=300, check=False,
        )  # fmt: skip


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Installed]:
    uv = _uv()
    root = tmp_path_factory.mktemp("wheel")
    assert not root.resolve().is_relative_to(REPO), "the install must be outside the checkout"
    dist = root / "dist"
    _run([uv, "build", "--quiet", "--out-dir", str(dist), str(REPO)], root)
    wheel = next(dist.glob("trackqa-*.whl"))
    sdist = next(dist.glob("trackqa-*.tar.gz"))
    # The locked runtime dependencies, with their hashes: what a release installs.
    requirements = root / "requirements.txt"
    export = [uv, "export", "--frozen", "--no-dev", "--no-emit-project", "--quiet",
              "--directory", str(REPO), "--output-file", str(requirements)]  # fmt: skip
    _run(export, root)
    venv = root / "venv"
    # The image's own install step (docker/Dockerfile runs the same script).
    _run([str(REPO / "docker" / "install.sh"), str(venv), str(requirements), str(wheel)], root,
         {**os.environ, "PYTHON": sys.executable})  # fmt: skip
    workdir = root / "elsewhere"
    workdir.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "TRACKQA_"))}
    env.update(PATH=f"{venv / 'bin'}:{env.get('PATH', '')}", PYTHONUNBUFFERED="1")
    yield Installed(wheel, sdist, venv, workdir, env)


def test_dockerfile_copies_what_exists_and_installs_with_the_tested_script() -> None:
    """No Docker engine runs here, so the Dockerfile is checked statically; its install step
    is ``docker/install.sh``, which the ``installed`` fixture runs in a plain venv."""
    lines = (REPO / "docker" / "Dockerfile").read_text().splitlines()
    copies = [line.split()[1:-1] for line in lines if line.startswith("COPY ")]
    sources = [src for args in copies if not args[0].startswith("--from") for src in args]
    assert sources, "the Dockerfile copies nothing from the context"
    for src in sources:
        assert (REPO / src).exists(), f"the Dockerfile copies {src}, which does not exist"
    text = "\n".join(lines)
    assert "COPY docker/install.sh /usr/local/bin/trackqa-install" in text
    assert "RUN trackqa-install /opt/trackqa /tmp/dist/requirements.txt" in text
    assert "uv export --frozen --no-dev" in text and "pip install -e" not in text
    stages = [line for line in lines if line.startswith("FROM ")]
    assert len(stages) == 2, "a build stage and a runtime stage"
    assert [line for line in lines if line.startswith("USER ")] == ["USER trackqa"]


def test_wheel_holds_the_dashboard_the_plotly_bundles_and_the_migrations(
    installed: Installed,
) -> None:
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    missing = [n for n in REQUIRED_IN_WHEEL if n not in names]
    assert not missing, f"missing from the wheel: {missing}"
    shipped = {n.rsplit("/", 1)[1] for n in names if n.startswith("app/_data/migrations/versions/")}
    in_repo = {p.name for p in (REPO / "migrations" / "versions").glob("*.py")}
    assert shipped == in_repo
    in_frontend = {
        str(p.relative_to(REPO / "frontend")) for p in (REPO / "frontend").rglob("*") if p.is_file()
    }
    packed = {n.removeprefix("app/_data/frontend/") for n in names if "_data/frontend/" in n}
    assert packed == in_frontend


def test_wheel_metadata_is_the_runtime_only(installed: Installed) -> None:
    with zipfile.ZipFile(installed.wheel) as z:
        meta_name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        meta = Parser().parsestr(z.read(meta_name).decode())
    assert meta["Version"] == __version__
    assert meta["License-Expression"] == "BSD-3-Clause"
    requires = " ".join(meta.get_all("Requires-Dist") or [])
    for tool in ("pytest", "mypy", "ruff", "hypothesis", "schemathesis", "playwright"):
        assert tool not in requires, f"{tool} is advertised in the wheel's metadata"
    assert not meta.get_all("Provides-Extra")


def test_sdist_keeps_the_repository_layout(installed: Installed) -> None:
    with tarfile.open(installed.sdist) as t:
        names = {n.split("/", 1)[1] for n in t.getnames() if "/" in n}
    for needed in ("frontend/index.html", "migrations/env.py", "vendor/plotly.js/LICENSE",
                   "uv.lock", "LICENSE", "pyproject.toml", "app/__init__.py"):  # fmt: skip
        assert needed in names, f"{needed} is missing from the sdist"


def test_installed_version_is_the_one_version(installed: Installed) -> None:
    assert installed.run("--version").stdout.strip() == f"trackqa {__version__}"


def test_installed_migrations_are_the_shipped_history(installed: Installed) -> None:
    history = installed.run("db", "history").stdout.splitlines()
    revisions = [line.split()[0] for line in history]
    in_repo = sorted(
        p.name.split("_", 1)[0] for p in (REPO / "migrations" / "versions").glob("*.py")
    )
    assert revisions == in_repo
    db = installed.workdir / "migrated.db"
    installed.run("db", "upgrade", "--db", f"sqlite:///{db}")
    current = installed.run("db", "current", "--db", f"sqlite:///{db}").stdout
    assert current.split()[0] == revisions[-1]


def test_installed_analyze_gives_the_checkouts_result_on_the_shipped_example(
    installed: Installed,
) -> None:
    from app.importers.csvfiles import read_frames_csv, read_poses_csv
    from app.qa import TrackingQA

    example = installed.data_dir / "examples" / "daily-quick"
    out = installed.run("analyze", str(example / "poses.csv"), str(example / "frames.csv"),
                        "--json").stdout  # fmt: skip
    document = json.loads(out)
    here = REPO / "docs" / "examples" / "daily-quick"
    qa = TrackingQA(read_poses_csv(here / "poses.csv"), read_frames_csv(here / "frames.csv"))
    expected = qa.analyze().to_dict()
    assert document["software_version"] == __version__
    assert document["verdict"]["status"] == expected["verdict"]["status"]
    assert document["calibration"]["R_HA"] == expected["calibration"]["R_HA"]
    assert document["evaluation"]["max_rmse"] == expected["evaluation"]["max_rmse"]


def test_installed_demo_serves_the_dashboard_and_its_plotly_bundle(
    installed: Installed, tmp_path: Path
) -> None:
    with demo_server(tmp_path, command=[installed.trackqa], env=installed.env) as srv:
        with urllib.request.urlopen(f"{srv.base_url}/api/v1/health", timeout=10) as r:
            assert json.load(r)["version"] == __version__
        with urllib.request.urlopen(f"{srv.base_url}/", timeout=10) as r:
            assert r.read() == (REPO / "frontend" / "index.html").read_bytes()
        with urllib.request.urlopen(f"{srv.base_url}/vendor/plotly-basic.min.js", timeout=10) as r:
            assert r.read() == (REPO / "vendor" / "plotly.js" / "plotly-basic.min.js").read_bytes()
        with urllib.request.urlopen(f"{srv.base_url}/docs", timeout=10) as r:
            assert r.geturl().endswith("/api/v1/docs")
    assert srv.login_url.startswith(srv.base_url)


def test_an_installation_without_its_migrations_says_so(installed: Installed) -> None:
    migrations = installed.data_dir / "migrations"
    hidden = migrations.with_name("migrations.hidden")
    migrations.rename(hidden)
    try:
        proc = installed.run("db", "upgrade", "--db", "sqlite:///never.db", check=False)
    finally:
        hidden.rename(migrations)
    assert proc.returncode == 2
    assert "migrations files are missing from this installation" in proc.stderr
    assert "reinstall the trackqa wheel" in proc.stderr


def _heredoc(script: Path) -> str:
    """The Python a container start script runs (``python - ... <<'PY'`` ... ``PY``)."""
    lines = script.read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.endswith("<<'PY'"))
    end = lines.index("PY", start + 1)
    return "\n".join(lines[start + 1 : end]) + "\n"


@pytest.mark.parametrize("name", ["prestart.sh", "agent-init.sh"])
def test_the_container_scripts_python_imports_what_exists(name: str) -> None:
    import ast
    import importlib

    for node in ast.walk(ast.parse(_heredoc(REPO / "docker" / name))):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("app"):
            module = importlib.import_module(node.module or "")
            for alias in node.names:
                assert hasattr(module, alias.name), f"{name}: {node.module}.{alias.name}"


def test_the_container_waits_for_the_configured_database(tmp_path: Path) -> None:
    env = {**os.environ, "TRACKQA_DATABASE_URL": f"sqlite:///{tmp_path / 'up.db'}"}
    r = subprocess.run(
        [sys.executable, "-", "5"],
        input=_heredoc(REPO / "docker" / "prestart.sh"),
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert r.returncode == 0 and "database is up" in r.stdout, r.stdout + r.stderr
