"""The figures of ``mvdeepsdf evaluate``: one grid per vehicle and one overview page of all vehicles.

Every point cloud here is an ``(N, 3)`` array in the canonical vehicle frame (docs/method.md section
2: x forward, y to the left, z up, origin at the centre of the box), or in the unit-sphere units the
evaluation scored in; the drawing only projects it. Two views, both orthographic 2D projections
(``ax.scatter`` on 2D axes, no mplot3d):

- ``side``: seen from the vehicle's right (the camera on -y, looking along +y): x to the right
  (front of the car on the right), z up; points coloured by nearness to the camera (-y).
- ``top``: seen from above (the camera on +z, looking down): x to the right, y up (the vehicle's
  left side at the top); points coloured by height (z), i.e. nearness to the camera too.

Nearness runs from dark (near) to light (far) on ``viridis_r``, over the ground truth's range.

Points are drawn far to near, so the near side covers the far one. Every panel of a figure shares
the ground truth's scale and centre, with equal aspect (one data unit is as long on both axes).

- :func:`vehicle_figure`: rows = the input sweeps (coloured by sweep), each method's (best) mesh
  points with its score, the ground truth; columns = the two views.
- :func:`overview_figure`: one cell per vehicle, the main method's points (blue) over the ground
  truth (grey), side view, titled with the vehicle id and its score; 4 cells a row.

The figures are deterministic: subsampling uses a fixed seed (:func:`subsample`) and the PNG carries
no version metadata, so the same inputs give the same bytes. matplotlib is imported inside the
drawing functions (Agg backend), so importing this module costs nothing.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "MAIN_METHOD",
    "VIEWS",
    "Layout",
    "MethodCloud",
    "OverviewCell",
    "main_method",
    "subsample",
    "vehicle_layout",
    "overview_layout",
    "vehicle_figure",
    "overview_figure",
]

MAIN_METHOD = "mvdeepsdf"
"""The method of the overview page when it was evaluated (else the last method)."""

VIEWS = (
    ("side", "side (from the right): x forward \u2192, z up", 0, 2, 1, -1.0),
    ("top", "top (from above): x forward \u2192, y left \u2191", 0, 1, 2, 1.0),
)
"""``(name, label, horizontal axis, vertical axis, depth axis, sign)``: the nearness to the camera
of a point ``p`` is ``sign * p[depth axis]`` (side: the camera is on -y; top: on +z)."""

DPI = 100
"""Dots per inch of the figures (the largest; a very tall overview uses fewer, see :func:`overview_layout`)."""
MAX_PIXELS = 65000
"""The most pixels along a side (Agg draws at most 2^16)."""
PANEL_W, PANEL_H, TITLE_H = 3.2, 2.2, 0.3
"""Vehicle grid: inches of one panel cell (width, height) and of the row title inside it."""
GAP, MARGIN, HEADER_H, FOOTER_H = 0.1, 0.15, 0.55, 0.1
"""Vehicle grid: inches between the two columns, at the left and right, above the rows, below them."""
CELL_W, CELL_H, CELL_TITLE_H, OVERVIEW_COLUMNS, OVERVIEW_HEADER_H = 3.0, 1.6, 0.4, 4, 0.5
"""Overview: inches of one cell (width, height), of its title, cells a row, inches of the page title."""
SEED = 0
"""Seed of the subsampling."""


@dataclass(frozen=True)
class MethodCloud:
    """One method's row of a vehicle grid."""

    title: str
    """Display title of the method (e.g. ``MV-DeepSDF``)."""
    points: np.ndarray
    """(N, 3) points sampled on the method's (best) mesh, canonical frame (or unit-sphere units)."""
    score: float
    """CD (synthetic) or ACD (wild), x 1e3."""
    recall: float | None = None
    """``wild``: recall in percent; None for ``synthetic``."""
    sweep_index: int | None = None
    """The chosen sweep of a per-sweep method; None otherwise."""


@dataclass(frozen=True)
class OverviewCell:
    """One vehicle of the overview page."""

    instance_id: str
    """The vehicle."""
    points: np.ndarray
    """(N, 3) points of the main method's (best) mesh, canonical frame (or unit-sphere units)."""
    gt: np.ndarray
    """(M, 3) ground-truth points, same frame."""
    score: float
    """CD / ACD x 1e3 of the main method."""
    recall: float | None = None
    """``wild``: recall in percent; None for ``synthetic``."""
    sweep_index: int | None = None
    """The chosen sweep of a per-sweep main method; None otherwise."""


@dataclass(frozen=True)
class Layout:
    """The size and grid of a figure."""

    rows: int
    """Panel rows."""
    cols: int
    """Panel columns."""
    width_in: float
    """Figure width, inches."""
    height_in: float
    """Figure height, inches."""
    dpi: int
    """Dots per inch the PNG is written with."""

    @property
    def width_px(self) -> int:
        """PNG width in pixels."""
        return int(round(self.width_in * self.dpi))

    @property
    def height_px(self) -> int:
        """PNG height in pixels."""
        return int(round(self.height_in * self.dpi))


def main_method(names: Sequence[str]) -> str:
    """The method of the overview page: ``mvdeepsdf`` when among ``names``, else the last one."""
    if not names:
        raise ValueError("main_method needs at least one method name")
    return MAIN_METHOD if MAIN_METHOD in names else names[-1]


def subsample(points: np.ndarray, n: int, seed: int = SEED) -> np.ndarray:
    """At most ``n`` rows of ``points`` ((N, ...) array), drawn without replacement with a fixed
    ``seed``, in their original order; ``points`` itself when it has ``n`` rows or fewer."""
    points = np.asarray(points)
    if len(points) <= n:
        return points
    return points[np.sort(np.random.default_rng(seed).choice(len(points), n, replace=False))]


def _metric(protocol: str, score: float, recall: float | None) -> str:
    text = ("ACD" if protocol == "wild" else "CD") + f" x 1e3 = {score:.2f}"
    return text if recall is None else f"{text}, recall {recall:.1f} %"


def _dpi(height_in: float) -> int:
    return max(10, min(DPI, int(MAX_PIXELS // height_in)))


def vehicle_layout(n_rows: int) -> Layout:
    """The layout of a vehicle grid of ``n_rows`` rows (sweeps row, if any, + methods + ground truth)
    and the two views as columns."""
    width = 2 * MARGIN + 2 * PANEL_W + GAP
    height = HEADER_H + n_rows * PANEL_H + FOOTER_H
    return Layout(rows=n_rows, cols=len(VIEWS), width_in=width, height_in=height, dpi=_dpi(height))


def overview_layout(n_cells: int, columns: int = OVERVIEW_COLUMNS) -> Layout:
    """The layout of an overview page of ``n_cells`` vehicles, ``columns`` a row (fewer when there are
    fewer vehicles); the dpi drops below :data:`DPI` only to keep the page under 65,000 pixels tall."""
    if n_cells < 1:
        raise ValueError("an overview needs at least one vehicle")
    cols = min(columns, n_cells)
    rows = -(-n_cells // cols)
    width = 2 * MARGIN + cols * CELL_W
    height = OVERVIEW_HEADER_H + rows * CELL_H + FOOTER_H
    return Layout(rows=rows, cols=cols, width_in=width, height_in=height, dpi=_dpi(height))


class _Frame:
    """The limits of every panel: the ground truth's box centre and one scale (data units an inch)."""

    def __init__(self, gt: np.ndarray, width_in: float, height_in: float, views: Sequence[tuple] = VIEWS, pad: float = 1.06):
        gt = np.asarray(gt, dtype=np.float64)
        lo, hi = gt.min(axis=0), gt.max(axis=0)
        self.centre = (lo + hi) / 2
        half = np.maximum((hi - lo) / 2, 1e-6)
        self.lo, self.hi = lo, hi
        self.width_in, self.height_in = width_in, height_in
        # one scale for all the views, so that every half-extent fits its axis
        self.per_inch = pad * max(max(half[h] / (width_in / 2), half[v] / (height_in / 2)) for _, _, h, v, _, _ in views)

    def limits(self, h: int, v: int) -> tuple[tuple[float, float], tuple[float, float]]:
        hw, hh = self.per_inch * self.width_in / 2, self.per_inch * self.height_in / 2
        return (self.centre[h] - hw, self.centre[h] + hw), (self.centre[v] - hh, self.centre[v] + hh)

    def nearness_range(self, d: int, sign: float) -> tuple[float, float]:
        a, b = sign * self.lo[d], sign * self.hi[d]
        return (min(a, b), max(a, b)) if a != b else (a - 1.0, a + 1.0)


def _style(ax: Any, frame: _Frame, h: int, v: int) -> None:
    xl, yl = frame.limits(h, v)
    ax.set_xlim(*xl)
    ax.set_ylim(*yl)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_color("0.8")


def _draw(ax: Any, points: np.ndarray, view: tuple, frame: _Frame, colours: np.ndarray | None = None,
          size: float = 1.8) -> None:
    """Scatter ``points`` (N, 3) projected on ``view``, far to near; coloured by nearness unless
    ``colours`` ((N, 4) RGBA) is given."""
    _, _, h, v, d, sign = view
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return
    near = sign * p[:, d]
    order = np.argsort(near, kind="stable")
    kw: dict[str, Any] = {"s": size, "linewidths": 0, "marker": "o"}
    if colours is None:
        lo, hi = frame.nearness_range(d, sign)
        ax.scatter(p[order, h], p[order, v], c=near[order], cmap="viridis_r", vmin=lo, vmax=hi, **kw)
    else:
        ax.scatter(p[order, h], p[order, v], c=colours[order], **kw)


def _png(fig: Any, dpi: int) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def vehicle_figure(instance_id: str, gt: np.ndarray, methods: Sequence[MethodCloud],
                   sweeps: Sequence[np.ndarray] | None = None, *, protocol: str = "synthetic",
                   max_points: int = 4000) -> bytes:
    """PNG bytes of one vehicle's grid.

    Args:
        instance_id: the vehicle (the figure's title).
        gt: (M, 3) ground-truth points (the true mesh's samples or, ``wild``, the cleaned stacked
            sweeps), canonical frame; sets every panel's scale.
        methods: one row each, in this order.
        sweeps: the input sweeps, each (N_k, 3) in the same frame (drawn as the first row, coloured
            by sweep); None or empty: no sweeps row.
        protocol: ``synthetic`` or ``wild`` (names the score CD or ACD).
        max_points: points drawn per panel at most (:func:`subsample`).

    The figure is :func:`vehicle_layout` ``(rows)`` big, e.g. 680 x 1825 px for 8 rows.
    """
    plt = _pyplot()
    sweeps = [np.asarray(s, dtype=np.float64).reshape(-1, 3) for s in (sweeps or [])]
    rows: list[tuple[str, np.ndarray, np.ndarray | None]] = []
    if sweeps:
        stacked = np.concatenate(sweeps)
        labels = np.concatenate([np.full(len(s), k) for k, s in enumerate(sweeps)])
        keep = subsample(np.arange(len(stacked)), max_points)
        cmap = plt.get_cmap("tab10" if len(sweeps) <= 10 else "tab20")
        colours = np.asarray(cmap(labels[keep] % cmap.N))
        rows.append((f"input: {len(sweeps)} sweep{'s' if len(sweeps) != 1 else ''} ({len(stacked)} points; colour = sweep)",
                     stacked[keep], colours))
    for m in methods:
        label = m.title + ("" if m.sweep_index is None else f" [sweep {m.sweep_index}]")
        rows.append((f"{label}: {_metric(protocol, m.score, m.recall)}", subsample(m.points, max_points), None))
    rows.append(("ground truth" + (" (stacked sweeps, outliers removed)" if protocol == "wild" else " (mesh samples)"),
                 subsample(gt, max_points), None))

    layout = vehicle_layout(len(rows))
    W, H = layout.width_in, layout.height_in
    ax_h = PANEL_H - TITLE_H - 0.05
    frame = _Frame(gt, PANEL_W, ax_h)
    fig = plt.figure(figsize=(W, H))
    fig.text(0.5, 1 - 0.2 / H, instance_id, ha="center", va="center", fontsize=11, weight="bold")
    for c, view in enumerate(VIEWS):
        x0 = MARGIN + c * (PANEL_W + GAP)
        fig.text((x0 + PANEL_W / 2) / W, 1 - 0.44 / H, view[1], ha="center", va="center", fontsize=8, color="0.3")
    for r, (title, points, colours) in enumerate(rows):
        top = HEADER_H + r * PANEL_H  # inches from the top
        fig.text(MARGIN / W, 1 - (top + TITLE_H * 0.55) / H, title, ha="left", va="center", fontsize=9)
        for c, view in enumerate(VIEWS):
            x0 = MARGIN + c * (PANEL_W + GAP)
            ax = fig.add_axes((x0 / W, 1 - (top + TITLE_H + ax_h) / H, PANEL_W / W, ax_h / H))
            _style(ax, frame, view[2], view[3])
            _draw(ax, points, view, frame, colours)
    return _png(fig, layout.dpi)


def overview_figure(cells: Sequence[OverviewCell], method_title: str, *, protocol: str = "synthetic",
                    columns: int = OVERVIEW_COLUMNS) -> bytes:
    """PNG bytes of the overview page: one side-view cell per vehicle, the main method's points
    (blue) over the ground truth's (grey), each cell on its own ground truth's scale.

    Args:
        cells: the vehicles, in this order (left to right, then down).
        method_title: display title of the main method (the page title).
        protocol: ``synthetic`` or ``wild`` (names the score CD or ACD).
        columns: cells a row.

    The page is :func:`overview_layout` ``(len(cells), columns)`` big (e.g. 1230 x 860 px for 20 vehicles).
    """
    plt = _pyplot()
    layout = overview_layout(len(cells), columns)
    W, H = layout.width_in, layout.height_in
    ax_w, ax_h = CELL_W - 0.1, CELL_H - CELL_TITLE_H - 0.05
    view = VIEWS[0]
    _, _, h, v, _, _ = view
    fig = plt.figure(figsize=(W, H))
    scores = np.array([c.score for c in cells])
    metric = "ACD" if protocol == "wild" else "CD"
    fig.text(0.5, 1 - 0.25 / H,
             f"{method_title} (blue) over the ground truth (grey), side view: {len(cells)} vehicles, "
             f"{metric} x 1e3 mean {scores.mean():.2f}, median {np.median(scores):.2f}",
             ha="center", va="center", fontsize=10, weight="bold")
    for i, cell in enumerate(cells):
        r, c = divmod(i, layout.cols)
        left, top = MARGIN + c * CELL_W + 0.05, OVERVIEW_HEADER_H + r * CELL_H
        sweep = "" if cell.sweep_index is None else f" [sweep {cell.sweep_index}]"
        fig.text((left + ax_w / 2) / W, 1 - (top + CELL_TITLE_H * 0.5) / H,
                 f"{cell.instance_id}{sweep}\n{_metric(protocol, cell.score, cell.recall)}",
                 ha="center", va="center", fontsize=7, linespacing=1.3)
        ax = fig.add_axes((left / W, 1 - (top + CELL_TITLE_H + ax_h) / H, ax_w / W, ax_h / H))
        frame = _Frame(cell.gt, ax_w, ax_h, views=(view,))  # the side view alone sets the scale
        _style(ax, frame, h, v)
        gt, pts = np.asarray(cell.gt, dtype=np.float64), np.asarray(cell.points, dtype=np.float64)
        ax.scatter(gt[:, h], gt[:, v], s=0.8, linewidths=0, color="0.65")
        ax.scatter(pts[:, h], pts[:, v], s=0.6, linewidths=0, color="tab:blue", alpha=0.7)
    return _png(fig, layout.dpi)
