"""Pictures of distances, with matplotlib (the optional extra ``plots``): a heatmap of a
matrix with rows reordered by hierarchical clustering, a 2D embedding of the shapes by
classical MDS (with its stress), and a shape coloured by the norm of its d^2 gradient.

Each function returns PNG bytes (and writes them to ``path`` when given).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np


def _figure(width=6.4, height=5.2):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, plt.figure(figsize=(width, height), dpi=100)


def _png(plt, fig, path: str | Path | None) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    data = buf.getvalue()
    if path is not None:
        Path(path).write_bytes(data)
    return data


def cluster_order(d2: np.ndarray) -> np.ndarray:
    """(n,) row order of a square matrix of squared distances by average-linkage
    hierarchical clustering of the distances (the identity for fewer than 3 rows)."""
    n = d2.shape[0]
    if n < 3 or d2.shape[0] != d2.shape[1]:
        return np.arange(n)
    from scipy.cluster.hierarchy import leaves_list, linkage
    from scipy.spatial.distance import squareform

    d = np.sqrt(np.maximum(np.nan_to_num(0.5 * (d2 + d2.T), nan=np.nanmax(d2)), 0.0))
    np.fill_diagonal(d, 0.0)
    return leaves_list(linkage(squareform(d, checks=False), method="average"))


def heatmap(
    d2: np.ndarray,
    row_labels: list[str],
    column_labels: list[str] | None = None,
    path: str | Path | None = None,
    title: str = "squared distances",
    layout: dict | None = None,
) -> bytes:
    """A heatmap of (r, c) squared distances; a square matrix's rows and columns reordered by
    hierarchical clustering, so that groups show as blocks. ``layout`` (a dict) receives the
    row order and the image's pixel box (left, top, right, bottom) in the PNG."""
    column_labels = row_labels if column_labels is None else column_labels
    order_r = cluster_order(d2) if d2.shape[0] == d2.shape[1] else np.arange(d2.shape[0])
    order_c = order_r if d2.shape[0] == d2.shape[1] else np.arange(d2.shape[1])
    m = d2[np.ix_(order_r, order_c)]
    plt, fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(m, cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="d^2")
    if len(order_r) <= 60:
        ax.set_yticks(range(len(order_r)), [row_labels[k] for k in order_r], fontsize=7)
    if len(order_c) <= 60:
        ax.set_xticks(range(len(order_c)), [column_labels[k] for k in order_c], fontsize=7, rotation=90)
    ax.set_title(title)
    fig.tight_layout()
    if layout is not None:
        fig.canvas.draw()
        box = ax.get_window_extent()
        height = fig.get_size_inches()[1] * fig.dpi
        layout.update(order=order_r, box=(box.x0, height - box.y1, box.x1, height - box.y0))
    return _png(plt, fig, path)


def mds(d2: np.ndarray, dim: int = 2) -> tuple[np.ndarray, float]:
    """Classical multidimensional scaling of squared distances (n, n): coordinates (n, dim)
    and the stress sqrt(sum (d_ij - |x_i - x_j|)^2 / sum d_ij^2)."""
    n = d2.shape[0]
    d2 = np.maximum(0.5 * (d2 + d2.T), 0.0)
    j = np.eye(n) - 1.0 / n
    b = -0.5 * j @ d2 @ j
    w, v = np.linalg.eigh(b)
    top = np.argsort(w)[::-1][:dim]
    x = v[:, top] * np.sqrt(np.maximum(w[top], 0.0))
    if x.shape[1] < dim:  # fewer shapes than dimensions: the missing coordinates are 0
        x = np.concatenate([x, np.zeros((n, dim - x.shape[1]))], axis=1)
    d = np.sqrt(d2)
    e = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    total = float((d**2).sum())
    stress = float(np.sqrt(((d - e) ** 2).sum() / total)) if total > 0 else 0.0
    return x, stress


def embedding(
    d2: np.ndarray, labels: list[str], path: str | Path | None = None, groups: list[str] | None = None
) -> tuple[bytes, np.ndarray, float]:
    """A 2D embedding of the shapes by classical MDS: (PNG, coordinates (n, 2), stress).
    Points coloured by ``groups`` (one a shape) where given; labels placed where they overlap
    no other label, and the rest numbered beside their points and named in a key."""
    x, stress = mds(d2)
    plt, fig = _figure(8.6, 5.6)
    ax = fig.add_axes((0.08, 0.08, 0.62, 0.84))
    if groups:
        for name in dict.fromkeys(groups):
            pick = np.array([g == name for g in groups])
            ax.scatter(x[pick, 0], x[pick, 1], s=30, label=name)
        ax.legend(fontsize=7, title="group", loc="best")
    else:
        ax.scatter(x[:, 0], x[:, 1], s=30, c="tab:blue")
    ax.set_title(f"classical MDS of the distances (stress {stress:.3f})")
    ax.set_aspect("equal", adjustable="datalim")
    keyed = place_labels(fig, ax, x, labels)
    if keyed:
        shown = keyed[:40]
        text = "\n".join(f"{k + 1}: {labels[i]}" for k, i in enumerate(shown))
        if len(keyed) > len(shown):
            text += f"\n... {len(keyed) - len(shown)} more"
        fig.text(0.72, 0.92, text, fontsize=6, va="top", family="monospace")
    return _png(plt, fig, path), x, stress


# where a label may go around its point (points of offset), tried in this order
LABEL_OFFSETS = ((4, 4), (4, -10), (-4, 4), (-4, -10), (6, -3), (-6, -3), (0, 8), (0, -14))


def place_labels(fig, ax, x: np.ndarray, labels: list[str]) -> list[int]:
    """Write each point's label (x (n, 2)) where its box lies inside the axes and overlaps no
    label already written and no point; the points whose label found no place get a number instead (the numbers
    may touch: they are short). Returns those points' indices, in numbering order."""
    from matplotlib.transforms import Bbox

    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    points = ax.transData.transform(x)
    frame = ax.get_window_extent(renderer)
    dots = [Bbox.from_bounds(px - 3, py - 3, 6, 6) for px, py in points]
    placed: list[Bbox] = []
    keyed: list[int] = []
    for i, text in enumerate(labels):
        for dx, dy in LABEL_OFFSETS:
            ha = "left" if dx >= 0 else "right"
            t = ax.annotate(text, x[i], fontsize=7, xytext=(dx, dy), textcoords="offset points", ha=ha)
            box = t.get_window_extent(renderer).expanded(1.05, 1.1)
            inside = frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1
            if (
                inside
                and not any(box.overlaps(b) for b in placed)
                and not any(box.overlaps(d) for j, d in enumerate(dots) if j != i)
            ):
                placed.append(box)
                break
            t.remove()
        else:
            keyed.append(i)
            ax.annotate(str(len(keyed)), x[i], fontsize=6, xytext=(3, 3), textcoords="offset points", color="0.3")
    return keyed


def gradient(
    vertices: np.ndarray,
    cells: np.ndarray,
    grad: np.ndarray,
    path: str | Path | None = None,
    title: str = "|d d^2 / d x| per vertex",
    target: tuple[np.ndarray, np.ndarray] | None = None,
    views: int = 1,
) -> bytes:
    """A shape coloured by the norm of its d^2 gradient per vertex: curves as coloured
    segments, surfaces as a shaded 3D surface (planar ones flat), ``target`` ((vertices,
    cells)) drawn faintly behind it; a 3D surface seen from ``views`` directions (1 to 3:
    front, side, top)."""
    norm = np.linalg.norm(grad, axis=1)
    from matplotlib import cm, colors

    scale = colors.Normalize(vmin=0.0, vmax=float(norm.max()) or 1.0)
    if cells.shape[1] == 1 and (vertices.shape[1] == 2 or not np.any(vertices[:, 2])):  # a planar point set
        plt, fig = _figure()
        ax = fig.add_subplot(1, 1, 1)
        if target is not None:
            _outline(ax, np.asarray(target[0], float), target[1], color="0.6", alpha=0.5, lw=1.0)
        dots = ax.scatter(vertices[:, 0], vertices[:, 1], c=norm, cmap="inferno", norm=scale, s=14)
        ax.set_aspect("equal", adjustable="datalim")
        fig.colorbar(dots, ax=ax, label="gradient norm")
        ax.set_title(title)
        return _png(plt, fig, path)
    if cells.shape[1] == 2:
        from matplotlib.collections import LineCollection

        plt, fig = _figure()
        ax = fig.add_subplot(1, 1, 1)
        if target is not None:
            _outline(ax, np.asarray(target[0], float), target[1], color="0.6", alpha=0.5, lw=1.0)
        segs = vertices[cells][:, :, :2]
        lines = LineCollection(segs, array=norm[cells].mean(axis=1), cmap="inferno", norm=scale, linewidths=2.5)
        ax.add_collection(lines)
        ax.autoscale()
        ax.set_aspect("equal", adjustable="datalim")
        fig.colorbar(lines, ax=ax, label="gradient norm")
        ax.set_title(title)
        return _png(plt, fig, path)

    def in_3d(v: np.ndarray) -> np.ndarray:
        return v if v.shape[1] == 3 else np.concatenate([v, np.zeros((len(v), 1))], 1)

    v = in_3d(vertices)
    directions = GRADIENT_VIEWS[: max(1, min(views, len(GRADIENT_VIEWS)))]
    plt, fig = _figure(6.4 if len(directions) == 1 else 4.6 * len(directions) + 1.0, 5.2)
    face_values = norm[cells].mean(axis=1)
    axes = []
    for k, (name, elev, azim) in enumerate(directions):
        ax = fig.add_subplot(1, len(directions), k + 1, projection="3d")
        if target is not None:
            w = in_3d(np.asarray(target[0], float))
            if np.shape(target[1])[1] == 1:
                ax.scatter(w[:, 0], w[:, 1], w[:, 2], color="0.6", alpha=0.3, s=4)
            else:
                ax.plot_trisurf(w[:, 0], w[:, 1], w[:, 2], triangles=target[1], color="0.7", alpha=0.15, linewidth=0)
        if cells.shape[1] == 1:  # a point set: its points coloured
            ax.scatter(v[:, 0], v[:, 1], v[:, 2], c=cm.inferno(scale(norm)), s=10, depthshade=False)
        else:
            surf = ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=cells, shade=False, linewidth=0)
            surf.set_facecolors(cm.inferno(scale(face_values)))
        ax.set_box_aspect(np.maximum(np.ptp(v, axis=0), 1e-9 * np.ptp(v).max()))  # true proportions
        if len(directions) > 1:
            ax.view_init(elev=elev, azim=azim)
            ax.set_title(name, fontsize=9)
        axes.append(ax)
    fig.colorbar(cm.ScalarMappable(norm=scale, cmap="inferno"), ax=axes, label="gradient norm", shrink=0.7)
    if len(directions) > 1:
        fig.suptitle(title)
    else:
        axes[0].set_title(title)
    return _png(plt, fig, path)


# a 3D gradient picture's directions: (name, elevation, azimuth) in degrees
GRADIENT_VIEWS = (("front", 20.0, -60.0), ("side", 20.0, 30.0), ("top", 90.0, -90.0))


def atlas(
    template: list[np.ndarray],
    cells: list[np.ndarray],
    deformed: list[list[np.ndarray]],
    statistics: dict,
    labels: list[str] | None = None,
    groups: list[str] | None = None,
    path: str | Path | None = None,
) -> bytes:
    """An atlas on one page: the explained variance of its modes, the subjects' scores on
    the first two (coloured by ``groups`` where given, the labels in a legend past 30
    subjects), the template (black) over each subject's deformed template (faint), and the
    first three modes side by side, the template shot to -2 and +2 standard deviations.
    ``template`` and ``cells`` one array an object ((m_k, d), (e_k, 2 or 3)),
    ``deformed[i][k]`` subject i's object k; surfaces are drawn by their edges in their
    first two coordinates."""
    plt, fig = _figure(13.5, 8.4)
    ev = np.asarray(statistics["explained_variance"], float)
    ax = fig.add_subplot(2, 3, 1)
    ax.bar(np.arange(1, len(ev) + 1), ev, color="tab:blue")
    ax.plot(np.arange(1, len(ev) + 1), np.cumsum(ev), "k.-", label="cumulative")
    ax.set_xlabel("mode")
    ax.set_ylabel("fraction of the variance")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="center right")
    ax.set_title("explained variance")
    scores = np.asarray(statistics["scores"], float).reshape(len(deformed), -1)
    ax = fig.add_subplot(2, 3, 2)
    x = scores[:, 0] if scores.shape[1] else np.zeros(len(scores))
    y = scores[:, 1] if scores.shape[1] > 1 else np.zeros(len(scores))
    if groups:
        for name in dict.fromkeys(groups):
            pick = np.array([g == name for g in groups])
            ax.scatter(x[pick], y[pick], s=30, label=name)
        ax.legend(fontsize=7, title="group")
    else:
        ax.scatter(x, y, s=30, c="tab:blue")
    if labels and len(labels) <= 30:
        for px, py, text in zip(x, y, labels):
            ax.annotate(text, (px, py), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("mode 1 score")
    ax.set_ylabel("mode 2 score")
    ax.set_title("the subjects' scores")
    ax = fig.add_subplot(2, 3, 3)
    for subject in deformed:
        for v, c in zip(subject, cells):
            _outline(ax, np.asarray(v), c, color="tab:orange", alpha=0.25, lw=0.8)
    for v, c in zip(template, cells):
        _outline(ax, np.asarray(v), c, color="black", alpha=1.0, lw=1.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("template (black), deformed onto each subject", fontsize=10)
    colours = {-2.0: "tab:blue", 2.0: "tab:red"}
    for m, mode in enumerate((statistics.get("modes") or [])[:3]):
        ax = fig.add_subplot(2, 3, 4 + m)
        for mesh in mode["meshes"]:
            if mesh["sd"] in colours:
                for v, c in zip(mesh["vertices"], cells):
                    _outline(ax, np.asarray(v), c, color=colours[mesh["sd"]], alpha=0.9, lw=1.0)
        for v, c in zip(template, cells):
            _outline(ax, np.asarray(v), c, color="black", alpha=0.6, lw=1.0)
        ax.set_aspect("equal", adjustable="datalim")
        share = 100 * float(mode["explained_variance"])
        ax.set_title(f"mode {m + 1} ({share:.0f}%): -2 sd blue, +2 sd red", fontsize=10)
    fig.tight_layout()
    return _png(plt, fig, path)


# a registration's overlay: what is drawn, how, in this order (the deformed source on top)
OVERLAY_STYLES = (
    ("source", {"color": "0.6", "alpha": 0.5, "lw": 0.8}),
    ("target", {"color": "tab:orange", "alpha": 0.9, "lw": 1.2}),
    ("deformed source", {"color": "tab:blue", "alpha": 0.9, "lw": 1.2}),
)


def overlay(
    sources: list[np.ndarray],
    targets: list[np.ndarray],
    deformed: list[np.ndarray],
    source_cells: list[np.ndarray],
    target_cells: list[np.ndarray],
    path: str | Path | None = None,
    title: str = "registration",
) -> bytes:
    """A registration at a glance: each object's source (grey), target (orange) and deformed
    source (blue) drawn by their edges (a surface's: its triangles' sides); planar shapes in
    one panel, 3D ones in three views (x-y, x-z, y-z). Arrays one an object: vertices
    (n, d), cells (e, 2 or 3)."""
    dim = max(np.asarray(v).shape[1] for v in [*sources, *targets])
    flat = dim == 2 or all(np.ptp(np.asarray(v)[:, 2]) == 0 for v in [*sources, *targets] if v.shape[1] > 2)
    views = [(0, 1)] if flat else [(0, 1), (0, 2), (1, 2)]
    plt, fig = _figure(5.6 * len(views), 5.2)
    drawn = (
        (sources, source_cells),
        (targets, target_cells),
        (deformed, source_cells),
    )
    for p, (i, j) in enumerate(views):
        ax = fig.add_subplot(1, len(views), p + 1)
        for (name, style), (shapes, cells) in zip(OVERLAY_STYLES, drawn):
            for v, c in zip(shapes, cells):
                _outline(ax, np.asarray(v, float)[:, [i, j]], c, **style)
            ax.plot([], [], color=style["color"], label=name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("xyz"[i])
        ax.set_ylabel("xyz"[j])
        if p == 0:
            ax.legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    return _png(plt, fig, path)


def _outline(ax, vertices: np.ndarray, cells: np.ndarray, **style) -> None:
    """A shape's edges (a surface's: its triangles' sides; a point set's points) in its first
    two coordinates."""
    from matplotlib.collections import LineCollection

    c = np.asarray(cells)
    color, alpha, lw = style["color"], style["alpha"], style["lw"]
    if c.shape[1] == 1:  # a point set: its points
        ax.scatter(vertices[c[:, 0], 0], vertices[c[:, 0], 1], color=color, alpha=alpha, s=4 * lw + 2, linewidths=0)
        ax.autoscale()
        return
    edges = c if c.shape[1] == 2 else np.concatenate([c[:, [0, 1]], c[:, [1, 2]], c[:, [2, 0]]])
    ax.add_collection(LineCollection(vertices[edges][:, :, :2], colors=color, alpha=alpha, linewidths=lw))
    ax.autoscale()
