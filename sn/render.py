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
    ax.add_collection3d(Poly3DCollection(V[F], facecolors=_shaded(V, F, colours), edgecolors="none",
                                         linewidths=0))
    for axis, (low, high) in zip("xyz", limits):
        getattr(ax, f"set_{axis}lim")(low, high)
    ax.set_box_aspect(limits[:, 1] - limits[:, 0], zoom=1.45)
    ax.view_init(elev=20, azim=-60)
    ax.set_axis_off()


def prediction_strip(truth: np.ndarray, predicted: np.ndarray, faces: np.ndarray, labels: Sequence[str],
                     error_scale: float, title: str = "") -> np.ndarray:
    """Ground truth (top row) above the prediction (bottom row, faces coloured by the mean
    vertex error of their corners, full red at `error_scale`) for each of the frames
    `truth`, `predicted` (frames, n, 3), as Fig. 6 lays them out. Returns RGB (H, W, 3) uint8."""
    frames = len(truth)
    fig = Figure(figsize=(1.9 * frames + 0.9, 4.0), dpi=100)
    canvas = FigureCanvasAgg(fig)
    # One box for every panel, so that the fall shows as motion between them.
    points = np.concatenate([truth.reshape(-1, 3), predicted.reshape(-1, 3)])
    low, high = points.min(0), points.max(0)
    centre, half = (low + high) / 2, max((high - low).max() / 2, 1e-9)
    limits = np.stack([centre - half, centre + half], axis=1)
    limits[2] = [min(low[2], 0.0), max(high[2], 0.0) + 1e-9]  # the ground z = 0 stays in view
    norm = Normalize(0.0, error_scale)
    for column in range(frames):
        top = fig.add_subplot(2, frames, column + 1, projection="3d")
        _draw_mesh(top, truth[column], faces, TRUTH_COLOUR, limits)
        top.set_title(labels[column], fontsize=9)
        error = np.linalg.norm(predicted[column] - truth[column], axis=1)
        bottom = fig.add_subplot(2, frames, frames + column + 1, projection="3d")
        _draw_mesh(bottom, predicted[column], faces, ERROR_COLOURS(norm(error[faces].mean(1))), limits)
    fig.text(0.005, 0.73, "truth", rotation=90, fontsize=9, va="center")
    fig.text(0.005, 0.27, "prediction", rotation=90, fontsize=9, va="center")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.02, right=0.9, bottom=0.02, top=0.88, wspace=0.0, hspace=0.05)
    bar = fig.add_axes([0.92, 0.08, 0.015, 0.35])
    fig.colorbar(ScalarMappable(norm, ERROR_COLOURS), cax=bar).set_label("vertex error (m)", fontsize=8)
    bar.tick_params(labelsize=7)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def height_field_grid(rows: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]], row_labels: Sequence[str],
                      height: float, title: str = "", edges: bool = False,
                      panel_titles: Sequence[Sequence[str]] | None = None) -> np.ndarray:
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
            ax.tripcolor(V[:, 0], V[:, 1], F, np.clip(V[:, 2], 0.0, height), shading="gouraud", cmap="gray",
                         vmin=0.0, vmax=height)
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
    fig.subplots_adjust(left=1.1 / fig.get_figwidth(), right=0.99, bottom=0.01,
                        top=1 - 0.35 / fig.get_figheight(), wspace=0.04, hspace=0.06)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
