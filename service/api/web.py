"""The web page at / (plain HTML, CSS and a small script shipped in the package, no build
step): upload, the shape list, a distance with its gradient picture, a matrix job with its
progress, heatmap and embedding. It uses the JSON API only."""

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
