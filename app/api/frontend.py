"""Serve the static dashboard in ``frontend/`` and the bundled plotly.js, without auth.

Hospital networks are often closed, so nothing is fetched from a CDN. The dashboard draws
with two partial plotly.js bundles kept in ``vendor/plotly.js/`` (basic: 2D scatter;
gl3d: adds scatter3d), a quarter and a third of the full bundle, which the ``plotly``
Python package ships as ``package_data/plotly.min.js`` and which is still served.
"""

from __future__ import annotations

import gzip
import mimetypes
import threading
from pathlib import Path

from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, Response

from app.resources import Asset, asset_dir

FRONTEND_DIR = asset_dir(Asset.FRONTEND)
VENDOR_DIR = asset_dir(Asset.PLOTLY)
#: The plotly.js release of the partial bundles in ``VENDOR_DIR`` (its README says how to update).
PLOTLY_PARTIAL_VERSION = "4.1.1"
#: The partial bundles by the name they are served under.
PLOTLY_PARTIALS = ("plotly-basic.min.js", "plotly-gl3d.min.js")
_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}
# The page must always see the newest files after an upgrade; they are small.
_NO_CACHE = {"Cache-Control": "no-cache"}


def plotly_bundle_path() -> Path:
    """Location of ``plotly.min.js`` inside the installed ``plotly`` package."""
    import plotly

    path = Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise FileNotFoundError(f"plotly.min.js not found in the plotly package at {path}")
    return path


#: No file in frontend/ has a longer path; a longer one is refused before touching the disk.
_MAX_PATH_CHARS = 200


def _static(relative: str) -> FileResponse:
    root = FRONTEND_DIR.resolve()
    # A NUL, a control character or an overlong name never names a file (and NUL made
    # the path functions raise ValueError, a 500).
    if len(relative) > _MAX_PATH_CHARS or not relative.isprintable():
        raise HTTPException(status_code=404, detail="not found: not a file name")
    missing = HTTPException(status_code=404, detail=f"not found: /{relative}")
    try:
        path = (root / relative).resolve()
        # Refuse anything that escapes frontend/ (``..``, absolute paths, symlinks out).
        found = path.is_relative_to(root) and path.is_file()
    except (OSError, ValueError):
        found = False
    if not found:
        raise missing
    media = _CONTENT_TYPES.get(path.suffix) or mimetypes.guess_type(path.name)[0]
    return FileResponse(path, media_type=media or "application/octet-stream", headers=_NO_CACHE)


router = APIRouter(include_in_schema=False)


@router.get("/")
def index() -> FileResponse:
    return _static("index.html")


_PLOTLY_CACHE = {"Cache-Control": "public, max-age=86400", "Vary": "Accept-Encoding"}
_gz_lock = threading.Lock()
_gz: dict[str, bytes] = {}


def plotly_gzip(bundle: Path | None = None) -> bytes:
    """A plotly.js bundle gzipped once per process (the full one: 4.8 MB to about 1.4 MB):
    compressing it per request would cost more time than the transfer saves on a local
    network."""
    with _gz_lock:
        path = str(bundle or plotly_bundle_path())
        if path not in _gz:
            _gz[path] = gzip.compress(Path(path).read_bytes(), compresslevel=9, mtime=0)
        return _gz[path]


def _accepts_gzip(request: Request) -> bool:
    for part in request.headers.get("accept-encoding", "").split(","):
        coding, _, params = part.strip().partition(";")
        if coding.strip().lower() in ("gzip", "*") and params.replace(" ", "") != "q=0":
            return True
    return False


def _bundle(request: Request, path: Path) -> Response:
    if _accepts_gzip(request):
        return Response(
            plotly_gzip(path),
            media_type=_CONTENT_TYPES[".js"],
            headers={**_PLOTLY_CACHE, "Content-Encoding": "gzip"},
        )
    return FileResponse(path, media_type=_CONTENT_TYPES[".js"], headers=_PLOTLY_CACHE)


@router.get("/vendor/plotly.min.js")
def plotly_js(request: Request) -> Response:
    """The full bundle of the ``plotly`` package; the dashboard itself loads the partial ones."""
    return _bundle(request, plotly_bundle_path())


@router.get("/vendor/{name}")
def plotly_partial_js(request: Request, name: str) -> Response:
    """Only the pages with plots load one (frontend/js/ui.js ``loadPlotly``)."""
    if name not in PLOTLY_PARTIALS or not (VENDOR_DIR / name).is_file():
        raise HTTPException(status_code=404, detail=f"not found: /vendor/{name[:100]}")
    return _bundle(request, VENDOR_DIR / name)


@router.get("/favicon.ico")
def favicon() -> FileResponse:
    return _static("favicon.svg")


@router.get("/css/{path:path}")
def css(path: str) -> FileResponse:
    return _static(f"css/{path}")


@router.get("/js/{path:path}")
def js(path: str) -> FileResponse:
    return _static(f"js/{path}")


def mount_frontend(app: FastAPI) -> None:
    """Add the dashboard routes to ``app``; call after the API routers are included.

    Static files and API answers are gzipped by ``GZipMiddleware`` (added in
    :func:`app.api.create_app`); plotly.js comes pre-compressed.
    """
    app.include_router(router)
