"""A one-page picture of a simulated retraction (matplotlib, Agg): rest and retracted tissue, the camera's
colour and depth images, the partial cloud and the query-grid labels."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from bro_console.camera.frames import RGBDFrame  # noqa: E402
from bro_console.sim.camera import TriangleMesh  # noqa: E402
from bro_console.sim.dissection import SimulatedDissection  # noqa: E402
from bro_console.sim.mechanics import RetractionResult  # noqa: E402

LABEL_COLOURS = ListedColormap(["#9ecae1", "#d62728", "#404040"])
_LIGHT = np.array([0.3, -0.4, 0.87])


def _shaded_surface(ax: Any, surface: TriangleMesh, colour: tuple[float, float, float]) -> None:
    vertices, faces = surface
    triangles = vertices[faces]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    shade = 0.35 + 0.65 * np.clip(normals @ (_LIGHT / np.linalg.norm(_LIGHT)), 0.0, 1.0)
    ax.add_collection3d(Poly3DCollection(triangles, facecolors=np.outer(shade, colour), edgecolors=(0, 0, 0, 0.15), linewidths=0.2))


def _tissue_crop(frame: RGBDFrame, margin_px: int = 12) -> tuple[slice, slice]:
    """Row and column slices of the image around the pixels that see tissue."""
    v, u = np.nonzero(frame.depth_m > 0)
    if v.size == 0:
        return slice(None), slice(None)
    h, w = frame.depth_m.shape
    return (
        slice(max(0, v.min() - margin_px), min(h, v.max() + margin_px + 1)),
        slice(max(0, u.min() - margin_px), min(w, u.max() + margin_px + 1)),
    )


def _frame_3d(ax: Any, points: np.ndarray, title: str) -> None:
    lo, hi = points.min(axis=0), points.max(axis=0)
    lo[2], hi[2] = 0.0, max(hi[2], 0.01)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 + 0.005
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(0.0, 2 * half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.view_init(elev=28, azim=-60)
    ax.set_title(title, fontsize=10)


def _discs_and_hinge(ax: Any, sim: SimulatedDissection, result: RetractionResult, z: float | None = None) -> None:
    """Draw the remaining discs (3D at height z, or 2D when z is None, with the hinge line and grid limits)."""
    theta = np.linspace(0, 2 * np.pi, 60)
    for i in sim.active_discs:
        disc = sim.scene.discs[i]
        xs, ys = disc.centre[0] + disc.radius_m * np.cos(theta), disc.centre[1] + disc.radius_m * np.sin(theta)
        if z is None:
            ax.plot(xs, ys, color="#d62728", lw=1.2)
        else:
            ax.plot(xs, ys, np.full_like(xs, z), color="#d62728", lw=1.2)
    if z is None:
        q = sim.query_points
        extent = np.abs(q[:, :2]).max() * 1.5
        for plane, style in ((result.plane, "k--"), (result.fold, "k:")):
            base, direction = plane.hinge_point(), plane.hinge_direction()
            line = base[None, :] + np.linspace(-extent, extent, 2)[:, None] * direction[None, :]
            ax.plot(line[:, 0], line[:, 1], style, lw=1.0)
        ax.set_xlim(q[:, 0].min() - 0.005, q[:, 0].max() + 0.005)
        ax.set_ylim(q[:, 1].min() - 0.005, q[:, 1].max() + 0.005)


def draw_retraction(
    path: Path,
    sim: SimulatedDissection,
    rest_surface: TriangleMesh,
    result: RetractionResult,
    frame: RGBDFrame,
    cloud: np.ndarray,
    labels: np.ndarray,
    q_star: int | None,
    summary: dict[str, Any],
) -> None:
    """Write the picture to ``path`` (PNG).

    Args:
        sim: the dissection, in its retracted state.
        rest_surface: the tissue surface before the retraction.
        result: the retraction; frame, cloud: what the camera saw; labels: (N,) ground truth {0, 1, 2}.
        q_star: index of the acquisition point, or None.
        summary: the run's numbers (shown in the title).
    """
    fig = plt.figure(figsize=(17, 10.5))
    pink = (0.86, 0.52, 0.52)
    all_points = np.vstack([rest_surface[0], result.positions])
    q = sim.query_points

    ax = fig.add_subplot(2, 3, 1, projection="3d")
    _shaded_surface(ax, rest_surface, pink)
    _discs_and_hinge(ax, sim, result, z=0.0)
    _frame_3d(ax, all_points, "rest tissue, attachment discs (red)")

    ax = fig.add_subplot(2, 3, 2, projection="3d")
    _shaded_surface(ax, sim.surface(), pink)
    grasp = result.positions[result.grasp_nodes]
    ax.scatter(*grasp.T, color="#1f77b4", s=14, depthshade=False, label="grasped band")
    _discs_and_hinge(ax, sim, result, z=0.0)
    if q_star is not None:
        ax.scatter(*q[q_star], marker="*", s=180, color="gold", edgecolors="k", depthshade=False, label="q*")
    ax.legend(loc="upper left", fontsize=8)
    _frame_3d(ax, all_points, f"retracted {np.rad2deg(result.angle):.0f} deg, {summary['seconds']:.2f} s")

    rows, cols = _tissue_crop(frame)
    ax = fig.add_subplot(2, 3, 3)
    ax.imshow(frame.color[rows, cols])
    ax.set_title("camera colour image (cropped to the tissue)", fontsize=10)
    ax.axis("off")

    ax = fig.add_subplot(2, 3, 4, projection="3d")
    shown = cloud[:: max(1, cloud.shape[0] // 6000)]
    ax.scatter(*shown.T, c=shown[:, 2], cmap="viridis", s=1.5, depthshade=False)
    ax.scatter(*sim.camera.eye, marker="^", color="k", s=40)
    _frame_3d(ax, all_points, f"partial point cloud ({cloud.shape[0]} points, from the depth image)")

    ax = fig.add_subplot(2, 3, 5)
    ax.scatter(q[:, 0], q[:, 1], c=labels, cmap=LABEL_COLOURS, vmin=-0.5, vmax=2.5, s=9, marker="s")
    _discs_and_hinge(ax, sim, result)
    lifted = result.plane.lifted(q)
    ax.scatter(q[lifted, 0], q[lifted, 1], s=1, color="white")
    if q_star is not None:
        ax.scatter(q[q_star, 0], q[q_star, 1], marker="*", s=220, color="gold", edgecolors="k", zorder=5)
    ax.set_aspect("equal")
    counts = summary["label_counts"]
    ax.set_title(
        f"labels: not attached {counts['not_attached']} (blue), attached {counts['attached']} (red), "
        f"occluded {counts['occluded']} (grey)\nwhite dots: lifted side; dashed: plane; dotted: fold line; red: discs",
        fontsize=9,
    )

    ax = fig.add_subplot(2, 3, 6)
    depth = np.where(frame.depth_m > 0, frame.depth_m, np.nan)[rows, cols]
    image = ax.imshow(depth, cmap="magma_r")
    fig.colorbar(image, ax=ax, shrink=0.7, label="depth (m)")
    ax.set_title("tissue-segmented depth image", fontsize=10)
    ax.axis("off")

    fig.suptitle(
        f"{summary['scene']} seed {summary['seed']}: {summary['tets']} tets, {summary['discs']} discs, "
        f"residual {summary['residual']:.1e} N, inverted {summary['inverted_elements']}, "
        f"pin drift {summary['max_pin_drift_m']:.1e} m, q* visible: {summary['q_star_visible']}",
        fontsize=12,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
