"""Headless pictures of meshes for TensorBoard and reports: matplotlib's Agg canvas, no
display, no global pyplot state."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize, to_rgba_array
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

ERROR_COLOURS = colormaps["RdYlGn_r"]  # green for small errors, red for large (Figs. 7 and 8)
TRUTH_COLOUR = (0.72, 0.78, 0.86)


LIGHT = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def _shaded(V: np.ndarray, F: np.ndarray, colours) -> np.ndarray:
    """RGBA face colours dimmed by a two-sided Lambertian light, so that the shape reads."""
    normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    rgba = to_rgba_array(colours)
    rgba = np.repeat(rgba, len(F), axis=0) if len(rgba) == 1 else rgba.copy()
    rgba[:, :3] *= (0.45 + 0.55 * np.abs(normals @ LIGHT))[:, None]
    return rgba


def _draw_mesh(ax, V: np.ndarray, F: np.ndarray, colours, limits: np.ndarray) -> None:
    ax.add_collection3d(Poly3DCollection(V[F], facecolors=_shaded(V, F, colours), edgecolors="none", linewidths=0))
    for axis, (low, high) in zip("xyz", limits):
        getattr(ax, f"set_{axis}lim")(low, high)
    ax.set_box_aspect(limits[:, 1] - limits[:, 0], zoom=1.45)
    ax.view_init(elev=20, azim=-60)
    ax.set_axis_off()


def _cube_limits(points: np.ndarray) -> np.ndarray:
    """Axis limits (3, 2) of the cube around `points` (n, 3), so that no axis is stretched."""
    low, high = points.min(0), points.max(0)
    centre, half = (low + high) / 2, max((high - low).max() / 2, 1e-9)
    return np.stack([centre - half, centre + half], axis=1)


def _fall_limits(points: np.ndarray) -> np.ndarray:
    """One box for every panel of a fall, so that it shows as motion between them, with the
    ground z = 0 in view."""
    limits = _cube_limits(points)
    limits[2] = [min(points[:, 2].min(), 0.0), max(points[:, 2].max(), 0.0) + 1e-9]
    return limits


def _error_faces(predicted: np.ndarray, truth: np.ndarray, faces: np.ndarray, norm: Normalize) -> np.ndarray:
    """Face colours by the mean vertex error of their corners."""
    return ERROR_COLOURS(norm(np.linalg.norm(predicted - truth, axis=1)[faces].mean(1)))


# Inches kept at a figure's right edge for its colour bar, ticks and label: a fixed fraction of
# the width cut the label off in figures of few columns.
COLOUR_BAR_INCHES = 0.95


def panels_right(fig: Figure) -> float:
    """The right edge of a figure's panels (subplots_adjust's `right`), left of its colour bar."""
    return 1 - COLOUR_BAR_INCHES / fig.get_figwidth()


def _colour_bar(fig: Figure, norm: Normalize, bottom: float, height: float, label: str) -> None:
    width = fig.get_figwidth()
    bar = fig.add_axes([1 - 0.8 / width, bottom, 0.16 / width, height])
    fig.colorbar(ScalarMappable(norm, ERROR_COLOURS), cax=bar).set_label(label, fontsize=8)
    bar.tick_params(labelsize=7)


def figure_pixels(canvas: FigureCanvasAgg) -> np.ndarray:
    """The drawn figure as RGB (H, W, 3) uint8."""
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def prediction_strip(
    truth: np.ndarray,
    predicted: np.ndarray,
    faces: np.ndarray,
    labels: Sequence[str],
    error_scale: float,
    title: str = "",
) -> np.ndarray:
    """Ground truth (top row) above the prediction (bottom row, faces coloured by the mean
    vertex error of their corners, full red at `error_scale`) for each of the frames
    `truth`, `predicted` (frames, n, 3), as Fig. 6 lays them out. Returns RGB (H, W, 3) uint8."""
    frames = len(truth)
    fig = Figure(figsize=(1.9 * frames + 0.9, 4.0), dpi=100)
    canvas = FigureCanvasAgg(fig)
    limits = _fall_limits(np.concatenate([truth.reshape(-1, 3), predicted.reshape(-1, 3)]))
    norm = Normalize(0.0, error_scale)
    for column in range(frames):
        top = fig.add_subplot(2, frames, column + 1, projection="3d")
        _draw_mesh(top, truth[column], faces, TRUTH_COLOUR, limits)
        top.set_title(labels[column], fontsize=9)
        bottom = fig.add_subplot(2, frames, frames + column + 1, projection="3d")
        _draw_mesh(
            bottom, predicted[column], faces, _error_faces(predicted[column], truth[column], faces, norm), limits
        )
    fig.text(0.005, 0.73, "truth", rotation=90, fontsize=9, va="center")
    fig.text(0.005, 0.27, "prediction", rotation=90, fontsize=9, va="center")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.02, right=panels_right(fig), bottom=0.02, top=0.88, wspace=0.0, hspace=0.05)
    _colour_bar(fig, norm, 0.08, 0.35, "vertex error (m)")
    return figure_pixels(canvas)


def prediction_columns(
    columns: Sequence[tuple[str, np.ndarray]],
    truth: np.ndarray,
    faces: np.ndarray,
    labels: Sequence[str],
    error_scale: float,
    title: str = "",
) -> np.ndarray:
    """Fig. 6's layout: a column per entry of `columns` ((name, frames (F, n, 3))), the first the
    ground truth, the others coloured by vertex error against `truth` (full red at
    `error_scale`), one row per frame, labelled by `labels`. Returns RGB (H, W, 3) uint8."""
    rows = len(labels)
    top = 0.7  # inches above the panels, for the title and the column names
    fig = Figure(figsize=(1.9 * len(columns) + 1.4, 1.9 * rows + top), dpi=100)
    canvas = FigureCanvasAgg(fig)
    limits = _fall_limits(np.concatenate([frames.reshape(-1, 3) for _, frames in columns]))
    norm = Normalize(0.0, error_scale)
    panels = 1 - top / fig.get_figheight() - 0.01
    for c, (name, frames) in enumerate(columns):
        for r in range(rows):
            ax = fig.add_subplot(rows, len(columns), r * len(columns) + c + 1, projection="3d")
            colours = TRUTH_COLOUR if c == 0 else _error_faces(frames[r], truth[r], faces, norm)
            _draw_mesh(ax, frames[r], faces, colours, limits)
            if r == 0:
                ax.set_title(name, fontsize=9)
    for r, label in enumerate(labels):
        fig.text(0.01, 0.01 + panels * (1 - (r + 0.5) / rows), label, rotation=90, fontsize=9, va="center")
    if title:
        fig.suptitle(title, fontsize=10, y=1 - 0.12 / fig.get_figheight())
    fig.subplots_adjust(
        left=0.03, right=panels_right(fig), bottom=0.01, top=1 - top / fig.get_figheight(), wspace=0.0, hspace=0.02
    )
    _colour_bar(fig, norm, 0.1, 0.3, "vertex error")
    return figure_pixels(canvas)


def height_field_grid(
    rows: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]],
    row_labels: Sequence[str],
    height: float,
    title: str = "",
    edges: bool = False,
    panel_titles: Sequence[Sequence[str]] | None = None,
) -> np.ndarray:
    """Height-field meshes (V (n, 3), F (m, 3)) seen from above, one row of panels per entry of
    `rows`, grey by z from 0 (black) to `height` (white), as the digits read; `edges` draws
    the triangulation, `panel_titles` (per row, per panel; "" for none) names panels, e.g. by
    label. Returns RGB (H, W, 3) uint8."""
    columns = max(len(row) for row in rows)
    fig = Figure(figsize=(1.25 * columns + 1.3, 1.3 * len(rows) + 0.35), dpi=100)
    canvas = FigureCanvasAgg(fig)
    for r, row in enumerate(rows):
        for c, (V, F) in enumerate(row):
            ax = fig.add_subplot(len(rows), columns, r * columns + c + 1)
            ax.tripcolor(
                V[:, 0],
                V[:, 1],
                F,
                np.clip(V[:, 2], 0.0, height),
                shading="gouraud",
                cmap="gray",
                vmin=0.0,
                vmax=height,
            )
            if edges:
                ax.triplot(V[:, 0], V[:, 1], F, color=(0.95, 0.45, 0.25), linewidth=0.12, alpha=0.45)
            ax.set_aspect("equal")
            ax.set_axis_off()
            if panel_titles and panel_titles[r][c]:
                ax.set_title(panel_titles[r][c], fontsize=7, pad=2)
            if c == 0:
                ax.text(-0.08, 0.5, row_labels[r], transform=ax.transAxes, fontsize=8, ha="right", va="center")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(
        left=1.1 / fig.get_figwidth(),
        right=0.99,
        bottom=0.01,
        top=1 - 0.35 / fig.get_figheight(),
        wspace=0.04,
        hspace=0.06,
    )
    return figure_pixels(canvas)


UNLABELLED_COLOUR = (0.55, 0.55, 0.55)
GEODESIC_ERROR_SATURATION = 0.1  # the paper's heat map saturates at 10 % of the geodesic diameter


def position_colours(V: np.ndarray, frequency: float = 1.5) -> np.ndarray:
    """RGB per vertex, each channel a sinusoid of one coordinate over the shape's bounding box: a
    colour map of higher frequency than plain xyz, so that a wrong match shows as a wrong hue."""
    low, high = V.min(0), V.max(0)
    return 0.5 + 0.45 * np.sin(2 * np.pi * frequency * (V - low) / np.maximum(high - low, 1e-12))


def true_map_colours(colours: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The target's vertex `colours` carried to the source through its labels `truth` (grey
    where unlabelled, -1)."""
    return np.where((truth >= 0)[:, None], colours[np.maximum(truth, 0)], UNLABELLED_COLOUR)


def geodesic_error_colours(error: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """RGB per source vertex of its normalised geodesic error, saturated at 10 % of the diameter
    (grey where unlabelled)."""
    heat = ERROR_COLOURS(Normalize(0.0, GEODESIC_ERROR_SATURATION)(np.nan_to_num(error)))[:, :3]
    return np.where((truth >= 0)[:, None], heat, UNLABELLED_COLOUR)


def correspondence_panels(
    source: tuple[np.ndarray, np.ndarray],
    target: tuple[np.ndarray, np.ndarray],
    predicted: np.ndarray,
    truth: np.ndarray,
    error: np.ndarray,
    title: str = "",
) -> np.ndarray:
    """The map of a pair as the paper's pipeline figure shows it, a colour map on the target
    transferred to the source through the predicted map ĵ and through the ground truth (grey
    where unlabelled), and the source's geodesic error heat map (saturated at 10 % of the target's
    diameter). `error` is each source vertex's normalised geodesic error, NaN where unlabelled.
    Returns RGB (H, W, 3) uint8."""
    (V1, F1), (V2, F2) = source, target
    colours = position_colours(V2)
    panels = [
        ("target, colour map", V2, F2, colours),
        ("source, predicted map", V1, F1, colours[predicted]),
        ("source, true map", V1, F1, true_map_colours(colours, truth)),
        ("source, geodesic error", V1, F1, geodesic_error_colours(error, truth)),
    ]
    fig = Figure(figsize=(10.5, 3.2), dpi=100)
    canvas = FigureCanvasAgg(fig)
    for k, (label, V, F, vertex_colours) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
        _draw_mesh(ax, V, F, np.clip(vertex_colours[F].mean(1), 0, 1), _cube_limits(V))
        ax.set_title(label, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.0, right=panels_right(fig), bottom=0.02, top=0.86, wspace=0.0)
    _colour_bar(fig, Normalize(0.0, GEODESIC_ERROR_SATURATION), 0.15, 0.6, "geodesic error / diameter")
    return figure_pixels(canvas)


def _line_chart(ax, x: np.ndarray, curves: dict[str, np.ndarray], dashed: set[str], styles, width: float) -> None:
    """One line per entry of `curves` against `x`: the names in `dashed` take the next
    (linestyle, grey) of `styles`, the others a colour of the cycle at `width`."""
    for label, curve in curves.items():
        if label in dashed:
            style, grey = next(styles)
            ax.plot(x, curve, label=label, linewidth=1.3, linestyle=style, color=grey)
        else:
            ax.plot(x, curve, label=label, linewidth=width)


def _chart_pixels(fig: Figure, canvas: FigureCanvasAgg, ax, xlabel: str, ylabel: str, title: str) -> np.ndarray:
    """The chart's axis labels, grid, legend and title, drawn into its pixels."""
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.grid(alpha=0.3, which="both")  # minor lines only where there are minor ticks: a log axis
    ax.tick_params(labelsize=8)
    ax.legend(fontsize=7, loc="lower right", framealpha=0.9)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return figure_pixels(canvas)


def accuracy_curves(
    thresholds: np.ndarray,
    curves: dict[str, np.ndarray],
    title: str = "",
    dashed: set[str] = frozenset(),
    normalisation: str = "geodesic error / diameter",
) -> np.ndarray:
    """The fraction of correct correspondences against the geodesic error bound (in units of the
    target's size: `normalisation` names them), one line per entry of `curves` (dashed for the
    names in `dashed`), on fixed axes so that runs compare."""
    fig = Figure(figsize=(4.6, 3.4), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    _line_chart(ax, thresholds, curves, dashed, iter([("--", "0.3"), (":", "0.3"), ("-.", "0.3")]), 1.6)
    ax.set_xlim(0, float(thresholds[-1]))
    ax.set_ylim(0, 1)
    return _chart_pixels(fig, canvas, ax, normalisation, "correct correspondences", title)


def error_per_frame(
    curves: dict[str, np.ndarray], contact: np.ndarray, title: str = "", dashed: set[str] = frozenset()
) -> np.ndarray:
    """The mean error per predicted frame (1-based), one line per entry of `curves` (dashed grey for
    the names in `dashed`, the no-learning rows), on a log scale, over a histogram of the predicted
    frame at which each sequence first touches the ground (`contact`, 1-based; < 1: before the
    window, skipped)."""
    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    frames = np.arange(1, len(next(iter(curves.values()))) + 1)
    bars = ax.twinx()
    inside = contact[(contact >= 1) & (contact <= frames[-1])]
    bars.hist(inside, bins=np.arange(0.5, frames[-1] + 1), color="0.85", zorder=0)
    bars.set_ylabel("sequences first touching the ground", fontsize=8, color="0.45")
    bars.tick_params(labelsize=7, colors="0.45")
    ax.set_zorder(bars.get_zorder() + 1)
    ax.patch.set_visible(False)
    styles = iter([("--", "0.35"), (":", "0.35"), ("-.", "0.1"), ((0, (4, 1, 1, 1, 1, 1)), "0.55")])
    _line_chart(ax, frames, curves, dashed, styles, 1.8)
    ax.set_yscale("log")
    ax.set_xlim(1, frames[-1])
    return _chart_pixels(fig, canvas, ax, "predicted frame", "smooth L1 per frame (mean over sequences)", title)


def shape_grid(
    rows: Sequence[Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]],
    row_labels: Sequence[str],
    column_labels: Sequence[str],
    title: str = "",
    view: tuple[float, float] = (20, -60),
) -> np.ndarray:
    """Shaded meshes (V, F, RGB per vertex) in a grid, one panel each, every panel in one box so
    that sizes compare, seen from `view` (elevation, azimuth in degrees). Returns RGB uint8."""
    columns, top = max(len(row) for row in rows), 0.8  # inches above the panels, for the title and column names
    fig = Figure(figsize=(2.2 * columns + 0.9, 2.2 * len(rows) + top), dpi=100)
    canvas = FigureCanvasAgg(fig)
    panels = 1 - top / fig.get_figheight()
    limits = _cube_limits(np.concatenate([V for row in rows for V, _, _ in row]))
    for r, row in enumerate(rows):
        for c, (V, F, colours) in enumerate(row):
            ax = fig.add_subplot(len(rows), columns, r * columns + c + 1, projection="3d")
            _draw_mesh(ax, V, F, np.clip(colours[F].mean(1), 0, 1), limits)
            ax.view_init(elev=view[0], azim=view[1])
            if r == 0 and c < len(column_labels):
                ax.set_title(column_labels[c], fontsize=9)
        fig.text(0.01, panels * (1 - (r + 0.5) / len(rows)), row_labels[r], rotation=90, fontsize=9, va="center")
    if title:
        fig.suptitle(title, fontsize=10, y=1 - 0.12 / fig.get_figheight())
    fig.subplots_adjust(left=0.4 / fig.get_figwidth(), right=0.99, bottom=0.0, top=panels, wspace=0.0, hspace=0.0)
    return figure_pixels(canvas)
