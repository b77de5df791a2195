"""The files the package serves and runs besides its code: the dashboard, the plotly.js
bundles, the database migrations and an example session.

The repository keeps them at its top level (``frontend/``, ``vendor/plotly.js/``,
``migrations/``, ``docs/examples/``); the wheel carries them inside the package, under
``app/_data/`` (the wheel's ``force-include`` in ``pyproject.toml``). An installed wheel
finds them with :mod:`importlib.resources`. An editable install of a checkout has no copy
in the package: there they are found in the source tree that the installer recorded in the
distribution's ``direct_url.json`` (PEP 610), so that an edit to the dashboard shows on
the next reload. Neither the working directory nor the location of this file is used.
"""

from __future__ import annotations

import json
import shutil
import sys
from enum import StrEnum
from functools import cache
from importlib import metadata, resources
from pathlib import Path
from urllib.parse import unquote, urlparse

DISTRIBUTION = "trackqa"


class Asset(StrEnum):
    """A directory of files shipped with the package: its name inside the package."""

    FRONTEND = "frontend"
    MIGRATIONS = "migrations"
    PLOTLY = "plotly.js"
    EXAMPLES = "examples"


#: Where each asset lives in a source checkout, relative to the project's root.
SOURCE_PATHS: dict[Asset, str] = {
    Asset.FRONTEND: "frontend",
    Asset.MIGRATIONS: "migrations",
    Asset.PLOTLY: "vendor/plotly.js",
    Asset.EXAMPLES: "docs/examples",
}


class MissingAssetError(RuntimeError):
    """The installation lacks a directory it needs: it is broken, and must be reinstalled."""


def editable_source_tree() -> Path | None:
    """The checkout an editable install points at, or ``None`` for a normal install."""
    try:
        text = metadata.distribution(DISTRIBUTION).read_text("direct_url.json")
    except metadata.PackageNotFoundError:
        return None
    if not text:
        return None
    try:
        info = json.loads(text)
    except ValueError:
        return None
    if not (isinstance(info, dict) and (info.get("dir_info") or {}).get("editable")):
        return None
    url = urlparse(str(info.get("url", "")))
    if url.scheme != "file":
        return None
    return Path(unquote(url.path))


@cache
def asset_dir(asset: Asset) -> Path:
    """The directory of ``asset`` in this installation.

    Raises :class:`MissingAssetError`, naming where it looked, when neither the package nor
    an editable install's source tree holds it.
    """
    packaged = resources.files("app") / "_data" / asset.value
    looked = [str(packaged)]
    if packaged.is_dir():
        return Path(str(packaged))
    tree = editable_source_tree()
    if tree is not None:
        candidate = tree / SOURCE_PATHS[asset]
        looked.append(str(candidate))
        if candidate.is_dir():
            return candidate
    raise MissingAssetError(
        f"trackqa's {asset.value} files are missing from this installation "
        f"(looked in {', '.join(looked)}); reinstall the trackqa wheel"
    )


def installed_command() -> str:
    """The ``trackqa`` console script of this installation, as a path a user can type.

    Beside the interpreter in a venv (``/opt/trackqa/bin/trackqa``), else as found on
    ``PATH``, else the bare name.
    """
    beside = Path(sys.executable).parent / "trackqa"
    if beside.is_file():
        return str(beside)
    return shutil.which("trackqa") or "trackqa"
