"""Pictures that show what they should: a clustered heatmap whose blocks are the groups, an
MDS embedding that separates them, a gradient picture; from Python, HTTP and the CLI."""

import io
import subprocess
import sys

import matplotlib.image as mpimg  # noqa: E402  (the 'plots' extra, which make installs)
import numpy as np
import pytest
from fastapi.testclient import TestClient

import service
from service.app import create_app
from service.interfaces import plots
from service.settings import Settings

from factories import deform, ellipse, icosphere, shape, write_vtk
from helpers import upload_arrays, wait


def two_groups():
    """Ellipses and five-armed stars, interleaved: (shapes, group of each)."""
    x, e = ellipse(40)
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    star = np.stack([(1 + 0.5 * np.cos(5 * t)) * np.cos(t), (1 + 0.5 * np.cos(5 * t)) * np.sin(t)], 1)
    shapes, groups = [], []
    for k in range(4):
        shapes += [(deform(x, 0.05, seed=k), e), (deform(star, 0.05, seed=10 + k), e)]
        groups += [0, 1]
    return shapes, np.array(groups)


def _cells(png: bytes, layout: dict, n: int) -> np.ndarray:
    """(n, n) mean brightness of each heatmap cell, from the PNG's pixels."""
    img = mpimg.imread(io.BytesIO(png))[..., :3]
    left, top, right, bottom = layout["box"]
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            y = int(top + (i + 0.5) * (bottom - top) / n)
            x = int(left + (j + 0.5) * (right - left) / n)
            out[i, j] = img[y - 2 : y + 3, x - 2 : x + 3].mean()
    return out


def test_the_heatmap_shows_the_groups_as_blocks(device):
    shapes, groups = two_groups()
    d2 = service.matrix(shapes, {"lengthscale": 0.3})
    layout = {}
    png = plots.heatmap(d2, [f"s{k}" for k in range(8)], layout=layout)
    assert mpimg.imread(io.BytesIO(png)).shape[:2] == (520, 640)
    order = layout["order"]
    g = groups[order]
    assert list(g) in ([0] * 4 + [1] * 4, [1] * 4 + [0] * 4)  # clustering put each group together
    bright = _cells(png, layout, 8)  # viridis: small d^2 dark, large bright
    same = g[:, None] == g[None, :]
    off = ~np.eye(8, dtype=bool)
    assert bright[same & off].max() < bright[~same].min()


def test_the_embedding_separates_two_groups(device):
    shapes, groups = two_groups()
    d2 = service.matrix(shapes, {"lengthscale": 0.3})
    png, x, stress = plots.embedding(d2, [f"s{k}" for k in range(8)])
    assert x.shape == (8, 2) and 0 <= stress < 0.5 and png[:4] == b"\x89PNG"
    c0, c1 = x[groups == 0].mean(0), x[groups == 1].mean(0)
    spread = max(np.linalg.norm(x[groups == g] - c, axis=1).max() for g, c in ((0, c0), (1, c1)))
    assert np.linalg.norm(c0 - c1) > 2 * spread


@pytest.mark.parametrize("kind", ["curve", "surface"])
def test_the_gradient_picture_colours_the_shape(kind, device):
    if kind == "curve":
        x, el = ellipse(40)
        y = deform(x, 0.2)
    else:
        x, el = icosphere(2)
        y = deform(x, 0.2)
    r = engine_distance(x, el, y, el)
    png = plots.gradient(x, el, r.source_gradient)
    img = mpimg.imread(io.BytesIO(png))[..., :3]
    assert img.shape[:2] == (520, 640)
    colourful = (img.max(axis=2) - img.min(axis=2)) > 0.2
    assert colourful.mean() > 0.01  # the shape is drawn in colour, not blank


def engine_distance(x, el, y, fl):
    return service.distance(shape(x, el), shape(y, fl), {"lengthscale": 0.5})


def test_pictures_over_http(tmp_path):
    shapes, groups = two_groups()
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        ids = [
            upload_arrays(c, x, e, name=f"{'ellipse' if g == 0 else 'star'}-{k}")["id"]
            for k, ((x, e), g) in enumerate(zip(shapes, groups))
        ]
        job = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        assert wait(c, job)["status"] == "succeeded"
        r = c.get(f"/jobs/{job}/heatmap.png")
        assert r.headers["content-type"] == "image/png" and r.content[:4] == b"\x89PNG"
        emb = c.get(f"/jobs/{job}/embedding").json()
        x = np.array(emb["coordinates"])
        assert x.shape == (8, 2) and emb["labels"][1] == "star-1"
        c0, c1 = x[groups == 0].mean(0), x[groups == 1].mean(0)
        assert np.linalg.norm(c0 - c1) > np.linalg.norm(x[groups == 0] - c0, axis=1).max()
        assert c.get(f"/jobs/{job}/embedding.png").content[:4] == b"\x89PNG"
        named = ["ellipse" if g == 0 else "star" for g in groups]
        assert c.get(f"/jobs/{job}/embedding.png", params={"groups": named}).content[:4] == b"\x89PNG"
        bad = c.get(f"/jobs/{job}/embedding.png", params={"groups": named[:3]})
        assert bad.status_code == 422 and "3 groups for 8 rows" in bad.json()["detail"]
        rect = c.post(
            "/matrices", json={"shapes": ids[:2], "columns": ids[2:4], "metric": {"lengthscale": 0.3}}
        ).json()["job_id"]
        wait(c, rect)
        assert c.get(f"/jobs/{rect}/embedding").status_code == 409


@pytest.mark.slow
def test_pictures_from_the_cli(tmp_path):
    shapes, _ = two_groups()
    paths = [write_vtk(tmp_path / f"s{k}.vtk", x, e.tolist()) for k, (x, e) in enumerate(shapes)]
    run = [sys.executable, "-m", "service"]
    out = subprocess.run(
        [
            *run,
            "matrix",
            *map(str, paths),
            "--lengthscale",
            "0.3",
            "-o",
            str(tmp_path / "m.npz"),
            "--plot",
            str(tmp_path / "h.png"),
            "--embedding",
            str(tmp_path / "e.png"),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert "embedding: classical MDS, stress" in out.stderr
    for name in ("h.png", "e.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    out = subprocess.run(
        [*run, "distance", str(paths[0]), str(paths[1]), "--lengthscale", "0.3", "--plot", str(tmp_path / "g.png")],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "g.png").read_bytes()[:4] == b"\x89PNG"


def test_the_embedding_s_labels_never_overlap(device):
    """Twenty shapes in two tight groups with long labels: every label written is clear of
    every other and of every point; the others are numbered and named in the key."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(4)
    x = np.concatenate([rng.normal(0, 0.05, (10, 2)), rng.normal(3, 0.05, (10, 2))])
    labels = [f"subject-{k:02d}-a-long-file-name.vtk" for k in range(20)]
    fig = plt.figure(figsize=(8.6, 5.6))
    ax = fig.add_axes((0.08, 0.08, 0.62, 0.84))
    ax.scatter(x[:, 0], x[:, 1])
    keyed = plots.place_labels(fig, ax, x, labels)
    renderer = fig.canvas.get_renderer()
    written = [t for t in ax.texts if t.get_text() in labels]
    boxes = [t.get_window_extent(renderer) for t in written]
    assert len(written) + len(keyed) == 20 and keyed  # crowded: some got a number
    frame = ax.get_window_extent(renderer)
    for i, a in enumerate(boxes):
        assert not any(a.overlaps(b) for b in boxes[i + 1 :])
        assert frame.x0 <= a.x0 and a.x1 <= frame.x1  # inside the picture's axes
    plt.close(fig)
    d2 = np.sum((x[:, None] - x[None]) ** 2, axis=2)
    png, _, _ = plots.embedding(d2, labels, groups=["a"] * 10 + ["b"] * 10)
    img = mpimg.imread(io.BytesIO(png))[..., :3]
    orange = (np.abs(img - np.array([1.0, 0.498, 0.055])).sum(axis=2) < 0.15).sum()  # tab:orange, group b
    assert orange > 20


def test_a_surface_s_gradient_picture_has_three_views_over_the_faint_target(device):
    x, f = icosphere(2)
    y = deform(x, 0.2) + [0.3, 0.0, 0.0]  # beside the source: the target shows in every view
    r = engine_distance(x, f, y, f)
    png = plots.gradient(x, f, r.source_gradient, target=(y, f), views=3)
    img = mpimg.imread(io.BytesIO(png))[..., :3]
    one = mpimg.imread(io.BytesIO(plots.gradient(x, f, r.source_gradient)))[..., :3]
    assert img.shape[1] > 2.5 * one.shape[1] // 1.2  # three panels side by side
    grey = (np.ptp(img, axis=2) < 0.03) & (img.mean(axis=2) > 0.6) & (img.mean(axis=2) < 0.95)
    thirds = np.array_split(grey, 3, axis=1)
    assert all(part.mean() > 0.002 for part in thirds)  # the faint target in each view
