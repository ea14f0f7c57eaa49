"""/docs (Swagger UI) and /redoc served with their assets from the installed package
``fastapi-offline``, so the API pages work with no internet access (FastAPI's own pages
load them from a CDN)."""

from __future__ import annotations

from pathlib import Path

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

ASSETS = Path(fastapi_offline.__file__).resolve().parent / "static"
ASSETS_URL = "/docs-assets"


def install(app: FastAPI) -> None:
    """Serve the two pages and their assets (create the app with docs_url=None, redoc_url=None)."""
    app.mount(ASSETS_URL, StaticFiles(directory=ASSETS), name="docs-assets")

    def page(request: Request, render, what: str, **assets) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        urls = {key: f"{root}{ASSETS_URL}/{name}" for key, name in assets.items()}
        return render(openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - {what}", **urls)

    @app.get("/docs", include_in_schema=False)
    async def swagger(request: Request) -> HTMLResponse:
        return page(
            request,
            get_swagger_ui_html,
            "Swagger UI",
            swagger_js_url="swagger-ui-bundle.js",
            swagger_css_url="swagger-ui.css",
            swagger_favicon_url="favicon.png",
        )

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        return page(
            request,
            lambda **kw: get_redoc_html(with_google_fonts=False, **kw),
            "ReDoc",
            redoc_js_url="redoc.standalone.js",
            redoc_favicon_url="favicon.png",
        )
