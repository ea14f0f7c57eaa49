"""The web page at / (plain HTML, CSS and scripts shipped in the package, no build step; its
3D viewer's three.js is vendored in web/vendor/ as one built file, tools/vendor-three):
upload, the shape list, the viewer, a distance with its gradient, a registration with its
live curve, a matrix job with its numbers, heatmap and embedding, an atlas. It uses the JSON
API only."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

PAGE = Path(__file__).resolve().parents[1] / "web"


def install(app: FastAPI) -> None:
    app.mount("/web", StaticFiles(directory=PAGE), name="web")

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(PAGE / "index.html", media_type="text/html")
