"""Offline pictures with matplotlib (Agg): meshes coloured by a scalar, and report plots.

- ``draw_mesh(ax, vertices (k,3), faces (f,3), values (k,) | None, ...)``: a triangle mesh
  on a 3D axis, faces coloured by the mean of their vertices' values, flat shaded.
- ``comparison_figure(path, panels, ...)``: meshes side by side on one shared colour
  scale (ground truth and each method's error), optionally with the posed collider.
- ``speed_error_plot`` / ``error_configurations_plot``: the evaluation report's figures.

Nothing here is used at run time (the ROS node publishes meshes, it never renders).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)  # no display: files only
    import matplotlib.pyplot as plt

    return plt


@dataclass
class Panel:
    """One mesh picture. vertices (k,3) world [m], faces (f,3), values (k,) or None."""

    title: str
    vertices: np.ndarray
    faces: np.ndarray
    values: np.ndarray | None = None


def draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, values: np.ndarray | None = None,
              cmap: str = "viridis", vmin: float | None = None, vmax: float | None = None,
              color=(0.75, 0.75, 0.78), alpha: float = 1.0, light=(0.3, -0.4, 0.85)):
    """Add a triangle mesh to a 3D axis. Faces get cmap(mean vertex value) (or ``color``),
    darkened by a Lambert term against ``light`` so the shape reads. Returns the
    ScalarMappable of the values (None without values)."""
    from matplotlib import cm, colors
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    V = np.asarray(vertices, np.float64)
    Fc = np.asarray(faces, np.int64)
    tri = V[Fc]  # (f, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    lam = 0.45 + 0.55 * np.abs(n @ (np.asarray(light) / np.linalg.norm(light)))
    sm = None
    if values is not None:
        fv = np.asarray(values, np.float64)[Fc].mean(axis=1)
        norm = colors.Normalize(vmin=np.min(fv) if vmin is None else vmin,
                                vmax=np.max(fv) if vmax is None else vmax)
        sm = cm.ScalarMappable(norm=norm, cmap=cmap)
        rgba = sm.to_rgba(fv)
    else:
        rgba = np.tile(np.r_[color, 1.0], (len(Fc), 1))
    rgba[:, :3] *= lam[:, None]
    rgba[:, 3] = alpha
    ax.add_collection3d(Poly3DCollection(tri, facecolors=rgba, edgecolors="none"))
    return sm


def _frame_axis(ax, points: np.ndarray, view_dir: np.ndarray | None) -> None:
    lo, hi = points.min(axis=0), points.max(axis=0)
    c, h = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
    ax.set_xlim(c[0] - h, c[0] + h)
    ax.set_ylim(c[1] - h, c[1] + h)
    ax.set_zlim(c[2] - h, c[2] + h)
    ax.set_box_aspect((1, 1, 1), zoom=1.15)
    if view_dir is not None:  # look along -view_dir (camera on the view_dir side)
        d = np.asarray(view_dir, np.float64) / max(np.linalg.norm(view_dir), 1e-30)
        ax.view_init(elev=np.degrees(np.arcsin(np.clip(d[2], -1, 1))),
                     azim=np.degrees(np.arctan2(d[1], d[0])))
    ax.set_axis_off()


def comparison_figure(path: str | Path, panels: list[Panel], *, label: str = "",
                      vmax: float | None = None, collider: tuple | None = None,
                      view_dir: np.ndarray | None = None, suptitle: str = "",
                      cmap: str = "viridis", focus: np.ndarray | None = None,
                      focus_radius: float | None = None) -> Path:
    """Panels side by side on one colour scale [0, vmax], one colour bar.

    collider: (vertices (c,3) world, faces) drawn translucent in every panel;
    focus / focus_radius: zoom on a ball around a world point (the contact) instead of
    framing the whole mesh."""
    plt = _pyplot()
    n = len(panels)
    fig = plt.figure(figsize=(2.8 * n + 0.8, 3.2), dpi=110)
    fig.subplots_adjust(left=0.0, right=0.9, bottom=0.0, top=0.88, wspace=0.0)
    vals = [p.values for p in panels if p.values is not None]
    vmax = float(vmax if vmax is not None else (max(np.max(v) for v in vals) if vals else 1.0))
    vmax = vmax if vmax > 0 else 1.0
    sm = None
    for i, p in enumerate(panels):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        ax.computed_zorder = False  # draw order = call order: the translucent collider on top
        s = draw_mesh(ax, p.vertices, p.faces, p.values, cmap=cmap, vmin=0.0, vmax=vmax)
        sm = s or sm
        if collider is not None:
            draw_mesh(ax, collider[0], collider[1], None, color=(0.3, 0.55, 0.9), alpha=0.25)
        if focus is not None and focus_radius:
            pts = np.asarray(focus)[None] + focus_radius * np.array([[-1, -1, -1], [1, 1, 1.0]])
        else:
            pts = np.asarray(p.vertices)
        _frame_axis(ax, pts, view_dir)
        ax.set_title(p.title, fontsize=9)
    if sm is not None:
        cb = fig.colorbar(sm, ax=fig.axes, shrink=0.7, pad=0.02)
        cb.set_label(label, fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=9)
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def speed_error_plot(path: str | Path, points: list[dict], sizes: list[dict] | None = None,
                     title: str = "") -> Path:
    """Time per evaluation (log x) against mean relative error: one point per method
    (dicts with name, ms_per_eval, relative_error_mean) and a line through the network
    sizes of the contact-centric field (dicts with widths, ms_per_eval, relative_error_mean)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.2), dpi=110)
    for p in points:
        ms = max(float(p["ms_per_eval"]), 1e-4)
        ax.scatter([ms], [p["relative_error_mean"]], s=40, zorder=3)
        ax.annotate(p["name"], (ms, p["relative_error_mean"]), textcoords="offset points",
                    xytext=(5, 4), fontsize=8)
    if sizes:
        s = sorted(sizes, key=lambda d: d["ms_per_eval"])
        ax.plot([max(d["ms_per_eval"], 1e-4) for d in s], [d["relative_error_mean"] for d in s],
                "k--", lw=0.8, marker="o", ms=4, label="contact-centric, widths")
        for d in s:
            ax.annotate("x".join(str(w) for w in d["widths"]),
                        (max(d["ms_per_eval"], 1e-4), d["relative_error_mean"]),
                        textcoords="offset points", xytext=(4, -10), fontsize=7)
        ax.legend(fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("time per evaluation [ms] (all nodes, one thread)")
    ax.set_ylabel("relative L2 error of u (mean over held-out samples)")
    ax.set_ylim(bottom=-0.03)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title, fontsize=9)
    return _save(plt, fig, path)


def _save(plt, fig, path: str | Path) -> Path:
    """Lay out, write and close a figure."""
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def error_configurations_plot(path: str | Path, counts: list[int], curves: dict[str, list[float]],
                              title: str = "") -> Path:
    """Mean held-out relative error against the number of training configurations."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.4, 4.0), dpi=110)
    for name, ys in curves.items():
        ax.plot(counts, ys, marker="o", label=name)
    ax.set_xscale("log", base=2)
    ax.set_xticks(counts)
    ax.set_xticklabels([str(c) for c in counts])
    ax.set_xlabel("training object configurations")
    ax.set_ylabel("relative L2 error of u (mean, held-out)")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    return _save(plt, fig, path)
