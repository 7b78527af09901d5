"""Log scans, transported kernels and occupancy maps to a `rerun <https://rerun.io>`_ recording.

Needs the optional dependency ``rerun-sdk`` (``pip install 'potmap[rerun]'``); importing this
module does not import it, creating a :class:`RerunLog` does. The recording goes to an
``.rrd`` file, open it with ``rerun FILE.rrd``.

What is logged (entity paths; 2-D world coordinates in metres):

``world/scan/hits``, ``world/scan/free``, ``world/scan/sensor``
    Per scan, on the ``scan`` sequence timeline: the returned beams' end points, free points
    sampled along the beams (``free_density`` per metre, as the maps are trained on) and the
    sensor position.
``world/kernels``
    Per scan, the kernels transported into it: one circle per kernel at its hinge with radius
    its lengthscale ``1 / sqrt(2 gamma)`` (``gamma`` is the RBF precision of
    :class:`~potmap.models.KernelMap`), red for a positive weight mean (occupied), blue for a
    negative one (free).
``map/probability``, ``map/std``
    An occupancy map as images (row 0 at the top = largest y; one pixel per ``resolution``
    metres, as :func:`potmap.export.rasterize` computes them), logged at the time of the last
    scan.

The file is written atomically: rerun streams into a temporary file in the destination folder,
which :meth:`RerunLog.close` moves onto the path; an error inside ``with RerunLog(...)`` leaves
no file (and any previous one untouched).

Examples
--------
>>> with RerunLog("drive.rrd") as rl:                                   # doctest: +SKIP
...     for i, scan in enumerate(scans):
...         rl.log_scan(i, scan)
...     rl.log_map(kernel_map)
"""

from __future__ import annotations

import inspect
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from ._validation import check_int, check_positive
from .data.sampling import DEFAULT_FREE_DENSITY, scan_to_points
from .data.scan import Scan
from .errors import PotmapError, ValidationError
from .features import gamma_to_lengthscale

__all__ = ["RerunLog", "RRD_MAGIC"]

log = logging.getLogger(__name__)

#: the first bytes of an ``.rrd`` file written by rerun-sdk >= 0.23
RRD_MAGIC = b"RRF2"

_HIT = (230, 60, 50)
_FREE = (70, 150, 230)
_SENSOR = (40, 180, 80)


def _import_rerun():
    try:
        import rerun
    except ImportError as exc:
        raise PotmapError(
            f"logging to rerun needs the optional dependency rerun-sdk, which is not installed "
            f"({exc}); install it with: pip install 'potmap[rerun]'") from None
    return rerun


class RerunLog:
    """A rerun recording written to an ``.rrd`` file (see the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` file to write (its folder is created).
    application_id : str, default "potmap"
        What the rerun viewer groups recordings by.
    timeline : str, default "scan"
        Name of the sequence timeline (the scan index).
    free_density : float, default 0.5
        Free points per metre drawn along each beam for ``world/scan/free`` (0 logs none).
    seed : int, default 0
        Seed of those draws (scan ``i`` uses ``(seed, i)``).

    Raises
    ------
    PotmapError
        rerun-sdk is not installed, or the folder cannot be written.

    Examples
    --------
    >>> rl = RerunLog("out/transfer.rrd")              # doctest: +SKIP
    >>> rl.log_scan(0, scan); rl.log_kernels(0, km)    # doctest: +SKIP
    >>> rl.close()                                     # doctest: +SKIP
    PosixPath('out/transfer.rrd')
    """

    def __init__(self, path: str | os.PathLike, *, application_id: str = "potmap",
                 timeline: str = "scan", free_density: float = DEFAULT_FREE_DENSITY,
                 seed: int = 0) -> None:
        self.path = Path(path)
        if not isinstance(application_id, str) or not application_id:
            raise ValidationError(f"application_id must be a non-empty string, got "
                                  f"{application_id!r}")
        if not isinstance(timeline, str) or not timeline:
            raise ValidationError(f"timeline must be a non-empty string, got {timeline!r}")
        self.timeline = timeline
        self.free_density = check_positive("free_density", free_density, strict=False)
        self.seed = check_int("seed", seed, minimum=0)
        if self.path.is_dir():
            raise ValidationError(f"path={str(self.path)!r} is a folder; allowed: a file path "
                                  "such as run.rrd")
        self._rr = _import_rerun()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp",
                                       dir=self.path.parent)
            os.close(fd)
        except OSError as exc:
            raise PotmapError(f"cannot write the rerun recording {self.path}: "
                              f"{exc.strerror or exc}") from exc
        self._tmp = Path(tmp)
        rr = self._rr
        if hasattr(rr, "new_recording"):  # rerun-sdk < 0.23
            self._rec = rr.new_recording(application_id)
        else:
            self._rec = rr.RecordingStream(application_id)
        try:
            self._rec.save(str(self._tmp))
        except Exception as exc:
            self._tmp.unlink(missing_ok=True)
            raise PotmapError(f"cannot write the rerun recording {self.path} "
                              f"({type(exc).__name__}: {exc})") from exc
        self._open = True
        self._last: int | None = None
        self.n_scans = 0

    # ------------------------------------------------------------------ helpers
    def _check_open(self) -> None:
        if not self._open:
            raise PotmapError(f"the rerun recording {self.path} is closed")

    def _at(self, index: int) -> None:
        index = check_int("index", index, minimum=0)
        sig = inspect.signature(self._rec.set_time).parameters
        if "sequence" in sig:
            self._rec.set_time(self.timeline, sequence=index)
        else:  # rerun-sdk < 0.23
            self._rec.set_time_sequence(self.timeline, index)
        self._last = index if self._last is None else max(self._last, index)

    # ------------------------------------------------------------------ logging
    def log_scan(self, index: int, scan: Scan) -> None:
        """Log one scan's hits, free points and sensor position at time ``index``."""
        self._check_open()
        if not isinstance(scan, Scan):
            raise ValidationError(f"scan must be a Scan, got {type(scan).__name__}")
        rr = self._rr
        self._at(index)
        self._rec.log("world/scan/hits", rr.Points2D(scan.hits(), radii=0.05, colors=_HIT))
        if self.free_density > 0:
            pts = scan_to_points(scan, free_density=self.free_density, scan_index=int(index),
                                 random_state=np.random.default_rng([self.seed, int(index)]))
            free = pts.X[pts.y == 0]
        else:
            free = np.zeros((0, 2))
        self._rec.log("world/scan/free", rr.Points2D(free, radii=0.03, colors=_FREE))
        self._rec.log("world/scan/sensor", rr.Points2D(scan.pose[None, :2], radii=0.3,
                                                       colors=_SENSOR))
        self.n_scans += 1

    def log_kernels(self, index: int, kernel_map, entity: str = "world/kernels") -> None:
        """Log kernels at time ``index``: circles at the hinges, radius the lengthscale
        ``1 / sqrt(2 gamma)``, red (weight mean > 0) or blue."""
        self._check_open()
        km = kernel_map.to_kernel_map() if hasattr(kernel_map, "to_kernel_map") else kernel_map
        for name in ("hinges", "gammas", "weight_mean"):
            if not hasattr(km, name):
                raise ValidationError(f"kernel_map must be a KernelMap (or have to_kernel_map), "
                                      f"got {type(kernel_map).__name__}")
        rr = self._rr
        self._at(index)
        colors = np.where((np.asarray(km.weight_mean) > 0)[:, None], _HIT, _FREE).astype(np.uint8)
        self._rec.log(entity, rr.Points2D(km.hinges, radii=gamma_to_lengthscale(km.gammas),
                                          colors=colors))

    def log_map(self, model, *, resolution: float | None = None, area=None,
                index: int | None = None, entity: str = "map") -> None:
        """Log a model's occupancy probability (and std, where it has one) as images.

        ``model``: anything :func:`potmap.export.rasterize` takes (KernelMap, TileStore,
        BHM, ...); ``index``: the time (default: the last scan logged, else 0).
        """
        self._check_open()
        from .export import rasterize

        raster = rasterize(model, resolution=resolution, area=area)
        rr = self._rr
        self._at(self._last if index is None and self._last is not None else (index or 0))
        self._rec.log(f"{entity}/probability",
                      rr.Image(np.flipud(raster.probability).astype(np.float32)))
        std = np.flipud(raster.std)
        if np.isfinite(std).any():
            self._rec.log(f"{entity}/std", rr.Image(np.nan_to_num(std).astype(np.float32)))

    # ------------------------------------------------------------------ closing
    def close(self) -> Path:
        """Finish the recording and move it onto ``path`` atomically. Returns the path."""
        if not self._open:
            return self.path
        self._open = False
        try:
            self._rec.flush()
            self._rec.disconnect()
            with open(self._tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(self._tmp, self.path)
        except OSError as exc:
            self._tmp.unlink(missing_ok=True)
            raise PotmapError(f"cannot write the rerun recording {self.path}: "
                              f"{exc.strerror or exc}") from exc
        log.info("wrote the rerun recording %s (%d scans)", self.path, self.n_scans)
        return self.path

    def abort(self) -> None:
        """Stop and delete the temporary file; ``path`` is left as it was."""
        if not self._open:
            return
        self._open = False
        try:
            self._rec.disconnect()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> RerunLog:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __repr__(self) -> str:
        state = "open" if self._open else "closed"
        return f"RerunLog({str(self.path)!r}, {state}, {self.n_scans} scans)"
