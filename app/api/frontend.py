"""Serve the static dashboard in ``frontend/`` and the bundled plotly.js, without auth.

Hospital networks are often closed, so nothing is fetched from a CDN: plotly.js comes from
the ``plotly`` Python package's own ``package_data/plotly.min.js``.
"""

from __future__ import annotations

import mimetypes
from pathlib import Path

from fastapi import APIRouter, FastAPI, HTTPException
from fastapi.responses import FileResponse

FRONTEND_DIR = Path(__file__).resolve().parents[2] / "frontend"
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


@router.get("/vendor/plotly.min.js")
def plotly_js() -> FileResponse:
    return FileResponse(
        plotly_bundle_path(),
        media_type=_CONTENT_TYPES[".js"],
        headers={"Cache-Control": "public, max-age=86400"},
    )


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
    """Add the dashboard routes to ``app``; call after the API routers are included."""
    app.include_router(router)
