"""``/api/v1/docs``: Swagger UI served from the installed ``fastapi-offline`` package.

FastAPI's default page loads Swagger UI from a CDN and starts it with an inline script;
on a closed hospital network the page stays blank, and the Content-Security-Policy forbids
inline script anyway. Here the assets come from the package (Swagger UI 5, which reads the
OpenAPI 3.1 schema FastAPI writes) and the start-up script is a file of its own.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response

DOCS_PATH = "/api/v1/docs"
OPENAPI_URL = "/api/v1/openapi.json"
#: The only files served from the bundle.
_ASSETS = {
    "swagger-ui.css": "text/css; charset=utf-8",
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "favicon.png": "image/png",
}
_PAGE = f"""<!doctype html>
<html lang="en">
<head>
  <meta charset="utf-8">
  <title>trackqa API</title>
  <link rel="stylesheet" href="{DOCS_PATH}/assets/swagger-ui.css">
  <link rel="icon" href="{DOCS_PATH}/assets/favicon.png">
</head>
<body>
  <noscript><p><a href="{OPENAPI_URL}">The OpenAPI schema (JSON)</a></p></noscript>
  <div id="swagger-ui"></div>
  <script src="{DOCS_PATH}/assets/swagger-ui-bundle.js"></script>
  <script src="{DOCS_PATH}/init.js"></script>
</body>
</html>
"""
_INIT = f"""window.ui = SwaggerUIBundle({{
  url: "{OPENAPI_URL}",
  dom_id: "#swagger-ui",
  deepLinking: true,
  presets: [SwaggerUIBundle.presets.apis],
  layout: "BaseLayout",
}});
"""

router = APIRouter(include_in_schema=False)


def swagger_ui_dir() -> Path:
    import fastapi_offline

    return Path(fastapi_offline.__file__).resolve().parent / "static"


@router.get("/docs")
def docs_redirect() -> RedirectResponse:
    """Where FastAPI apps usually keep their docs; this one keeps them under the API's prefix."""
    return RedirectResponse(DOCS_PATH, status_code=308)


@router.get(DOCS_PATH)
def docs_page() -> HTMLResponse:
    return HTMLResponse(_PAGE, headers={"Cache-Control": "no-cache"})


@router.get(f"{DOCS_PATH}/init.js")
def docs_init() -> Response:
    return Response(_INIT, media_type="text/javascript; charset=utf-8")


@router.get(DOCS_PATH + "/assets/{name}")
def docs_asset(name: str) -> FileResponse:
    if name not in _ASSETS:
        raise HTTPException(status_code=404, detail=f"not found: {name[:100]}")
    return FileResponse(
        swagger_ui_dir() / name,
        media_type=_ASSETS[name],
        headers={"Cache-Control": "public, max-age=86400"},
    )
