"""Drawing a simulated world, its route and a few scans to a PNG (matplotlib, Agg canvas)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.scan import ScanSequence
from ..errors import ValidationError

__all__ = ["plot_world"]

_COLOURS = {"building": "#8c8c8c", "wall": "#3a3a3a", "kerb": "#c8b88a", "fence": "#8b5a2b",
            "parked_car": "#4a7ab5", "pole": "#222222", "tree": "#3f8f3f",
            "furniture": "#b07d48", "car": "#d9534f", "pedestrian": "#e69f00"}


def plot_world(world_or_scans, out_png: str | Path, route=None, scans=None, *,
               n_scans: int = 4, t: float | None = None, title: str | None = None,
               dpi: int = 150) -> Path:
    """Draw the world's polygons, roads, a route and a few scans; write ``out_png``.

    Parameters
    ----------
    world_or_scans : World or ScanSequence
        A scan sequence from :func:`potmap.sim.simulate` regenerates its world from the
        metadata; its poses are the route and a few of its scans are drawn. (A scan file is
        read by the caller, e.g. with :func:`potmap.io.load_scans`: ``sim`` does not import
        ``io``.)
    out_png : str or Path
    route : Route or array-like (n, 2|3), optional
    scans : ScanSequence or list of Scan, optional
        Scans to draw (``n_scans`` of them, evenly spaced): rays faint, hits as dots.
    n_scans : int
    t : float, optional
        Time at which moving agents are drawn (default: the first drawn scan's time, or 0).
    title : str, optional
    dpi : int

    Returns
    -------
    Path
        ``out_png``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.figure import Figure

    from .simulate import world_from_metadata
    from .world import World

    if isinstance(world_or_scans, ScanSequence):
        seq = world_or_scans
        world = world_from_metadata(seq.metadata)
        if scans is None:
            scans = seq
        if route is None:
            route = seq.poses
    elif isinstance(world_or_scans, World):
        world = world_or_scans
    else:
        raise ValidationError(
            "world_or_scans must be a World or a ScanSequence (read a scan file with "
            f"potmap.io.load_scans first), got {type(world_or_scans).__name__}")
    drawn = []
    if scans is not None and len(scans):
        k = min(int(n_scans), len(scans))
        idx = np.unique(np.linspace(0, len(scans) - 1, k).round().astype(int)) if k > 0 else []
        drawn = [scans[int(i)] for i in idx]
    if t is None:
        t = drawn[0].time if drawn else 0.0

    fig = Figure(figsize=(10.5, 9))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if world.roads is not None:
        for r in world.roads.roads:
            ax.plot(r.centerline[:, 0], r.centerline[:, 1], color="#d0d0d0",
                    lw=0.6 if r.kind == "door" else 1.0, ls="--", zorder=1)
    by_kind: dict[str, list[np.ndarray]] = {}
    for poly, kind in zip(world.polygons, world.kinds, strict=True):
        by_kind.setdefault(kind, []).append(poly)
    for kind, ps in by_kind.items():
        c = _COLOURS.get(kind, "#666666")
        ax.add_collection(PolyCollection(ps, facecolors=c, edgecolors=c, linewidths=0.3,
                                         zorder=2, label=kind))
    for a in world.agents:
        c = _COLOURS.get(a.kind, "#d9534f")
        ax.add_collection(PolyCollection([a.polygon(t)], facecolors=c, edgecolors="k",
                                         linewidths=0.3, zorder=4))
    if route is not None:
        rp = route.poses if hasattr(route, "poses") else np.asarray(route, dtype=np.float64)
        ax.plot(rp[:, 0], rp[:, 1], color="#1f77b4", lw=1.2, zorder=5, label="route")
        ax.plot(rp[:1, 0], rp[:1, 1], "o", color="#1f77b4", ms=4, zorder=5)
    for s in drawn:
        ends = s.endpoints()
        o = np.broadcast_to(s.origin, ends.shape)
        ax.add_collection(LineCollection(np.stack([o, ends], axis=1), colors="#ff7f0e",
                                         linewidths=0.2, alpha=0.35, zorder=3))
        h = s.hits()
        ax.plot(h[:, 0], h[:, 1], ".", color="#d62728", ms=1.5, zorder=6)
    x0, y0, x1, y1 = world.bounds
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    name = world.name or "custom world"
    ax.set_title(title or f"{name} (seed {world.seed}): {world.n_polygons} polygons, "
                 f"{world.n_segments} segments, {len(world.agents)} agents")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.tight_layout()
    from ..io.atomic import atomic_write

    return atomic_write(Path(out_png), lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
