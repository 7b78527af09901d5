"""A map as it is being fitted, served live to Foxglove (``potmap fit --live``).

:class:`LiveMap` runs the Foxglove SDK's WebSocket server (on ``127.0.0.1`` by default) and
publishes, while a map is fitted:

``/scan`` (``foxglove.LaserScan``, frame ``base_scan``)
    Every scan, as measured (a beam without a return has range ``inf``; a reading dropped
    on loading, such as a bag's NaN, is NaN, so that every beam keeps its angle).
``/tf`` (``foxglove.FrameTransform``, ``map`` -> ``base_scan``)
    The pose of every scan.
``/map_grid`` (``foxglove.Grid``, frame ``map``)
    The map so far, with float32 fields ``p_occupied`` and ``std``, as
    :func:`~potmap.export.foxglove_mcap.write_foxglove_mcap` writes it. It is predicted over
    the area the scans have covered so far, at most ``hz`` times a second, at the finest
    resolution (down to 5 cm, at most ``max_cells`` cells) whose prediction takes at most
    5 % of the time since the previous map, from the cost per cell that the maps before it
    took (the first has at most 10,000 cells); a map that takes longer anyway delays the
    next. So the maps add about 5 % to the fit, however slow the model's prediction is. Nothing is predicted while no client is subscribed and nothing is recorded. The
    final map has the full resolution (``max_cells``).

When the fit ends, the final map (over the model's whole area) is published, the recording
(``record=FILE.mcap``: the same stream, through the SDK's MCAP sink) is closed and moved
into place atomically, and the server keeps serving the final map for ``linger`` seconds
(None: until Ctrl-C), then stops. Foxglove connects to ``ws://127.0.0.1:PORT``
(*Open connection* > *Foxglove WebSocket*); ``docs/foxglove-layout.json`` is a layout for
these topics.

The publisher hangs off the fits' own progress hooks: :meth:`LiveMap.scan_hook` off
:func:`potmap.models.pipeline.map_scans` (BHM), :meth:`LiveMap.region_hook` off the
``on_region`` of :func:`potmap.models.abhm.fit_abhm_scans` (ABHM: the scans first, then each
region's map as it completes, joined with the regions before it) and
:meth:`LiveMap.transfer_hook` off the ``on_scan`` of
:func:`potmap.mapping.distributed.distributed_transfer` (POT / RePOT: the transported
kernels so far, fused as the transport fuses them; the final map is the result, refined for
RePOT).

Needs ``foxglove-sdk`` (``pip install "potmap[foxglove]"``).

Examples
--------
>>> from potmap.models import BayesianHilbertMap
>>> from potmap.models.pipeline import map_scans
>>> with LiveMap(port=8765, hz=2.0, linger=10.0) as live:           # doctest: +SKIP
...     model = BayesianHilbertMap(area=scans.bounds())
...     map_scans(model, scans, progress=live.scan_hook(model, scans))
...     live.finish(model)
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import check_int, check_positive
from ..data.raster import check_area, default_resolution, model_bounds
from ..data.scan import Scan
from ..errors import PotmapError, ValidationError
from ..io.atomic import current_umask
from .foxglove_mcap import (
    GRID_TOPIC,
    MAP_FRAME,
    _kernel_map_of,
    grid_message,
    import_foxglove,
    kernels_message,
)
from .raster import rasterize

__all__ = ["LiveMap", "DEFAULT_PORT", "DEFAULT_HZ", "MAX_LIVE_CELLS", "SCAN_TOPIC", "TF_TOPIC",
           "SENSOR_FRAME", "check_live_options", "check_live"]

log = logging.getLogger(__name__)

#: Foxglove's usual WebSocket port
DEFAULT_PORT = 8765
#: maps per second
DEFAULT_HZ = 2.0
#: the most cells of a live map
MAX_LIVE_CELLS = 250_000
SCAN_TOPIC = "/scan"
TF_TOPIC = "/tf"
SENSOR_FRAME = "base_scan"
#: a live map may take at most this share of the time between two maps
_MAP_SHARE = 0.05
#: the most cells of the first live map (before a cost per cell is known), and the fewest of any
_FIRST_CELLS = 10_000
_FEWEST_CELLS = 2_000
#: the finest cell of a live map, metres
_FINEST = 0.05
#: margin (m) around the covered area
_PAD = 1.0


def check_live_options(*, port: int = DEFAULT_PORT, hz: float = DEFAULT_HZ,
                       linger: float | None = None, record: str | os.PathLike | None = None,
                       host: str = "127.0.0.1", **others: Any) -> dict:
    """The options of :class:`LiveMap`, checked, with ``record`` as the path it writes
    (``others``, e.g. ``notify``, are passed through); raises before any work. Does not
    import the SDK (:func:`check_live` does).

    Examples
    --------
    >>> check_live_options(port=0, hz=5)["hz"]
    5.0
    >>> check_live_options(hz=float("nan"))
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: hz must be finite (a number of maps per second > 0), got nan
    """
    port = check_int("port", port, minimum=0)
    if port > 65535:
        raise ValidationError(f"port must be in 0..65535 (0: any free port), got {port!r}")
    try:
        hz_f = float(hz)
    except (TypeError, ValueError):
        raise ValidationError(f"hz must be a number of maps per second > 0, got {hz!r}") from None
    if not math.isfinite(hz_f):
        raise ValidationError(f"hz must be finite (a number of maps per second > 0), got {hz!r}")
    hz_f = check_positive("hz", hz_f)
    if linger is not None:
        linger = check_positive("linger", linger, strict=False)
    if not isinstance(host, str) or not host:
        raise ValidationError(f"host must be a non-empty string, got {host!r}")
    if record is not None:
        record = Path(record)
        if record.is_dir() or (record.suffix.lower() != ".mcap"
                               and (record := record.with_name(record.name + ".mcap")).is_dir()):
            raise ValidationError(f"record={str(record)!r} is a folder; allowed: a file path "
                                  "such as run.mcap")
        d = record.parent
        while not d.exists() and d != d.parent:
            d = d.parent
        if not d.is_dir() or not os.access(d, os.W_OK | os.X_OK):
            raise PotmapError(f"cannot write the recording {record}: {d} is not a writable "
                              "folder")
    return {**others, "port": port, "hz": hz_f, "linger": linger, "record": record,
            "host": host}


def check_live(options: dict) -> dict:
    """:func:`check_live_options` of ``options``, and the SDK imported: everything that can
    be said about a live view before its server starts.

    Examples
    --------
    >>> check_live({"port": 0, "hz": 0})
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: hz must be > 0, got 0.0
    """
    if not isinstance(options, dict):
        raise ValidationError(f"live must be a dict of LiveMap options, got "
                              f"{type(options).__name__}")
    opts = check_live_options(**options)
    import_foxglove("--live")
    if opts["port"]:
        _probe_port(opts["host"], opts["port"])
    return opts


def _probe_port(host: str, port: int) -> None:
    """Raise the error of a port in use now, before a long load (the server binds later)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError:
        return  # the server says what is wrong with the host
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise _bind_error(exc, host, port) from None


def _even_beams(angles: np.ndarray, ranges: np.ndarray) -> tuple[float, float, np.ndarray]:
    """``(start, end, ranges)`` on evenly spaced beams, as a ``foxglove.LaserScan`` has them:
    a scan whose unusable readings were dropped (a bag's NaN, ``-inf``) gets NaN where they
    were, so that every beam keeps its angle."""
    if angles.size == 0:
        return 0.0, 0.0, ranges
    start, end = float(angles[0]), float(angles[-1])
    if angles.size > 2:
        d = np.diff(angles)
        step, top = float(d.min()), float(d.max())
        if step > 0 and top - step > 1e-6 * top:
            idx = np.rint((angles - angles[0]) / step).astype(np.int64)
            if (np.all(np.diff(idx) > 0) and idx[-1] < 16 * angles.size
                    and np.allclose(angles[0] + idx * step, angles, atol=0.25 * step)):
                full = np.full(int(idx[-1]) + 1, np.nan)
                full[idx] = ranges
                return start, start + float(idx[-1]) * step, full
    return start, end, ranges


def _wait_port_free(host: str, port: int, timeout: float = 5.0) -> bool:
    """Wait until a server could listen on ``host:port`` again; whether it could."""
    import socket

    try:
        family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except OSError:
        return True
    end = time.monotonic() + timeout
    while True:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
                return True
            except OSError:
                pass
        if time.monotonic() >= end:
            log.warning("port %d on %s still in use %.0f s after the server stopped", port,
                        host, timeout)
            return False
        time.sleep(0.002)


def _bind_error(exc: Exception, host: str, port: int) -> PotmapError:
    msg = str(exc)
    if "in use" in msg.lower():
        return PotmapError(f"port={port} is in use on {host}; allowed: a free port (--port), or "
                           "0 for any free one")
    return PotmapError(f"cannot serve Foxglove on {host}:{port}: {msg}")


class LiveMap:
    """A Foxglove WebSocket server of a map being fitted (see the module docstring).

    Parameters
    ----------
    port : int, default 8765
        0 takes any free port (:attr:`port` tells which).
    hz : float, default 2
        The most maps per second.
    linger : float, optional
        Seconds to keep serving the final map after :meth:`finish`; None: until Ctrl-C.
    record : path, optional
        Also write the stream to this MCAP file (``.mcap`` appended when missing).
    host : str, default "127.0.0.1"
    max_cells : int, default 250000
        The most cells of a map: the final map's; a live map has fewer when its prediction
        would take more than 5 % of the time since the previous one.
    notify : callable, optional
        ``notify(message)`` when the server starts and when the final map is served.
    on_final : callable, optional
        ``on_final(model)`` in :meth:`finish`, after the final map is published and the
        recording is closed, before the server lingers: e.g. to save the map first
        (``potmap fit --live`` does), so that it is on disk however the linger ends.

    Raises
    ------
    ValidationError
        A bad option.
    PotmapError
        foxglove-sdk is not installed, the port is in use, or ``record`` cannot be written.
    """

    def __init__(self, *, port: int = DEFAULT_PORT, hz: float = DEFAULT_HZ,
                 linger: float | None = None, record: str | os.PathLike | None = None,
                 host: str = "127.0.0.1", max_cells: int = MAX_LIVE_CELLS,
                 notify: Callable[[str], None] | None = None,
                 on_final: Callable[[Any], None] | None = None) -> None:
        opts = check_live_options(port=port, hz=hz, linger=linger, record=record, host=host)
        self.hz, self.linger, self.record, self.host = (opts["hz"], opts["linger"],
                                                        opts["record"], opts["host"])
        self.max_cells = check_int("max_cells", max_cells, minimum=1)
        self._notify = notify
        if on_final is not None and not callable(on_final):
            raise ValidationError(f"on_final must be callable, got {on_final!r}")
        self._on_final = on_final
        fg = self._fg = import_foxglove("--live")
        self._tmp: Path | None = None
        self._writer = None
        self._server = None
        if self.record is not None:
            try:
                self.record.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(prefix=f".{self.record.name}.", suffix=".tmp",
                                           dir=self.record.parent)
                os.close(fd)
            except OSError as exc:
                raise PotmapError(f"cannot write the recording {self.record}: "
                                  f"{exc.strerror or exc}") from exc
            self._tmp = Path(tmp)
        self._ctx = ctx = fg.Context()
        ch = fg.channels
        self._scan_ch = ch.LaserScanChannel(SCAN_TOPIC, context=ctx)
        self._tf_ch = ch.FrameTransformChannel(TF_TOPIC, context=ctx)
        self._grid_ch = ch.GridChannel(GRID_TOPIC, context=ctx)
        try:
            self._server = fg.start_server(name="potmap", host=self.host, port=opts["port"],
                                           context=ctx)
        except Exception as exc:
            self._cleanup_record()
            raise _bind_error(exc, self.host, opts["port"]) from None
        self.port = int(self._server.port)
        if self._tmp is not None:
            try:
                self._writer = fg.open_mcap(self._tmp, allow_overwrite=True, context=ctx)
            except Exception as exc:
                self._stop_server()
                self._cleanup_record()
                raise PotmapError(f"cannot write the recording {self.record}: {exc}") from exc
        self._open = True
        self._bounds: list[float] | None = None
        self._pending: list[Scan] = []
        m = fg.messages
        self._identity = m.Pose(position=m.Vector3(x=0.0, y=0.0, z=0.0),
                                orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        self._cell_cost: float | None = None  # seconds per cell of a live map, measured
        self._last_scan = None
        self._final: list = []
        self._agg = None
        self.n_scans = 0
        self.n_maps = 0
        self._say(f"serving Foxglove on {self.url}")
        # the clock of the maps starts once the server is up (and notify has returned)
        self._next_map = self._last_map = time.monotonic()
        self._next_map += 1.0 / self.hz

    # ------------------------------------------------------------------ helpers
    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` of the server."""
        return f"ws://{self.host}:{self.port}"

    def _say(self, msg: str) -> None:
        log.info(msg)
        if self._notify is not None:
            self._notify(msg)

    def _check_open(self) -> None:
        if not self._open:
            raise PotmapError("the live map is closed")

    def _wanted(self, channel) -> bool:
        return bool(channel.has_sinks())

    # ------------------------------------------------------------------ publishing
    def publish_scan(self, index: int, scan: Scan) -> None:
        """Publish one scan and its pose; the scan grows the area of the live map."""
        self._check_open()
        if not isinstance(scan, Scan):
            raise ValidationError(f"scan must be a Scan, got {type(scan).__name__}")
        self._pending.append(scan)  # its extent is taken when a map is made
        self.n_scans += 1
        self._last_scan = (index, scan)
        if self._wanted(self._tf_ch) or self._wanted(self._scan_ch):
            tf, ls = self._scan_messages(scan)
            self._tf_ch.log(tf)
            self._scan_ch.log(ls)

    def _covered(self) -> list[float] | None:
        """``[xmin, ymin, xmax, ymax]`` of the scans' poses and hits so far (None: no scan)."""
        if self._pending:
            pts = np.vstack([np.vstack([s.hits(), s.pose[None, :2]]) for s in self._pending])
            self._pending.clear()
            lo, hi = pts.min(0), pts.max(0)
            b = self._bounds
            self._bounds = [lo[0], lo[1], hi[0], hi[1]] if b is None else [
                min(b[0], lo[0]), min(b[1], lo[1]), max(b[2], hi[0]), max(b[3], hi[1])]
        return self._bounds

    def _scan_messages(self, scan: Scan):
        """``(FrameTransform, LaserScan)`` of a scan."""
        m = self._fg.messages
        x, y, th = (float(v) for v in scan.pose)
        stamp = m.Timestamp.from_epoch_secs(max(0.0, float(scan.time)))
        tf = m.FrameTransform(timestamp=stamp, parent_frame_id=MAP_FRAME,
                              child_frame_id=SENSOR_FRAME,
                              translation=m.Vector3(x=x, y=y, z=0.0),
                              rotation=m.Quaternion(x=0.0, y=0.0, z=math.sin(th / 2),
                                                    w=math.cos(th / 2)))
        start, end, ranges = _even_beams(scan.angles,
                                         np.where(scan.returned, scan.ranges, np.inf))
        ls = m.LaserScan(timestamp=stamp, frame_id=SENSOR_FRAME,
                         pose=self._identity, start_angle=start, end_angle=end,
                         ranges=ranges.tolist())
        return tf, ls

    def _area(self, model, covered: bool):
        area = None
        try:
            area = check_area(model_bounds(model))
        except (PotmapError, ValueError, AttributeError):
            area = None
        b = self._covered()
        if covered and b is not None:
            seen = (b[0] - _PAD, b[1] - _PAD, b[2] + _PAD, b[3] + _PAD)
            if area is None:
                return check_area(seen)
            inter = (max(area[0], seen[0]), max(area[1], seen[1]),
                     min(area[2], seen[2]), min(area[3], seen[3]))
            return check_area(inter) if inter[2] > inter[0] and inter[3] > inter[1] else area
        if area is None and b is not None:
            return check_area((b[0] - _PAD, b[1] - _PAD, b[2] + _PAD, b[3] + _PAD))
        return area

    def _grid(self, model, covered: bool, max_cells: int | None = None):
        area = self._area(model, covered)
        if area is None:
            raise ValidationError("cannot tell the live map's area: no scans yet and the model "
                                  "has no bounds")
        res = default_resolution(area, max_cells=max_cells or self.max_cells, finest=_FINEST)
        raster = rasterize(model, resolution=res, area=area)
        t = 0.0 if self._last_scan is None else float(self._last_scan[1].time)
        return grid_message(self._fg, raster, time=t), raster.width * raster.height

    def _live_cells(self, now: float) -> int:
        """The most cells of a live map now: what 5 % of the time since the last map
        buys at the measured cost per cell."""
        if self._cell_cost is None:
            return min(self.max_cells, _FIRST_CELLS)
        budget = _MAP_SHARE * max(1.0 / self.hz, now - self._last_map)
        return int(min(self.max_cells, max(_FEWEST_CELLS, budget / self._cell_cost)))

    def map_due(self) -> bool:
        """Whether a live map is due now (the rate limit, and someone to send it to)."""
        return time.monotonic() >= self._next_map and self._wanted(self._grid_ch)

    def publish_map(self, model, *, force: bool = False) -> bool:
        """Publish ``model``'s map over the area covered so far, when one is due (always
        with ``force``). Returns whether a map was published."""
        self._check_open()
        if not force and not self.map_due():
            return False
        t0 = time.monotonic()
        msg, cells = self._grid(model, covered=True, max_cells=self._live_cells(t0))
        self._grid_ch.log(msg)
        t1 = time.monotonic()
        self._cell_cost = (t1 - t0) / max(cells, 1)
        self._last_map = t1
        self._next_map = t1 + max(1.0 / self.hz - (t1 - t0),
                                  (t1 - t0) * (1.0 / _MAP_SHARE - 1.0))
        self.n_maps += 1
        return True

    # ------------------------------------------------------------------ hooks
    def scan_hook(self, model, scans: Sequence[Scan],
                  progress: Callable[[int, int], None] | None = None
                  ) -> Callable[[int, int], None]:
        """A ``progress(done, total)`` for :func:`~potmap.models.pipeline.map_scans`: after
        each scan, its scan and pose, and the map when one is due; then ``progress``."""
        def hook(done: int, total: int) -> None:
            self.publish_scan(done - 1, scans[done - 1])
            self.publish_map(model)
            if progress is not None:
                progress(done, total)
        return hook

    def region_hook(self, scans: Sequence[Scan]) -> Callable[[int, int, Any], None]:
        """An ``on_region(done, total, kernel_map)`` for ABHM's regions
        (:func:`~potmap.models.abhm.fit_abhm_scans`): the scans and poses at the first region
        (the fit has read them all), then, as each region completes, the map joined so far,
        over the area its regions cover (every region's map is sent, whatever ``hz``)."""
        state = {"sent": False}

        def hook(done: int, total: int, kernel_map) -> None:
            if not state["sent"]:
                state["sent"] = True
                for i, s in enumerate(scans):
                    self.publish_scan(i, s)
            if self._wanted(self._grid_ch) and len(kernel_map):
                self.publish_map(kernel_map, force=True)
        return hook

    def transfer_hook(self, atoms: Sequence | None = None,
                      then: Callable[[int, Scan, Any], None] | None = None
                      ) -> Callable[[int, Scan, Any], None]:
        """An ``on_scan(index, scan, kernels)`` for the transport: ``then(index, scan,
        kernels)`` first (when given: another ``on_scan``, e.g. the rerun log's), then the
        scan, its pose, and the transported kernels so far (fused in cells of the atoms'
        hinge spacing, as :class:`~potmap.transport.ParameterTransport` fuses them) as the
        map when one is due."""
        from ..transport.aggregate import KernelAggregator, default_delta

        try:
            delta = default_delta([a.hinges * a.scale_m for a in atoms]) if atoms else None
        except (AttributeError, TypeError):
            delta = None
        agg = KernelAggregator("fuse", **({} if delta is None else {"delta": delta}))
        self._agg = agg

        def hook(index: int, scan: Scan, km) -> None:
            if then is not None:
                then(index, scan, km)
            agg.add(km, scan=int(index), time=float(scan.time))
            self.publish_scan(index, scan)
            if agg.n_kernels and self.map_due():
                self.publish_map(agg.kernel_map())
        return hook

    # ------------------------------------------------------------------ the end
    def finish(self, model) -> None:
        """Publish the final map over the model's whole area (and its kernels), close the
        recording, call ``on_final(model)``, keep serving for ``linger`` seconds or until Ctrl-C, then stop."""
        self._check_open()
        fg = self._fg
        msgs = [(self._grid_ch, self._grid(model, covered=False)[0])]
        km = _kernel_map_of(model)
        if km is not None:
            kch = fg.channels.PointCloudChannel("/map_kernels", context=self._ctx)
            msgs.append((kch, kernels_message(fg, km)))
        for ch, msg in msgs:
            ch.log(msg)
        self.n_maps += 1
        self._close_record()
        if self._on_final is not None:
            self._on_final(model)
        if self._last_scan is not None:  # sent again while lingering, with the map
            tf, ls = self._scan_messages(self._last_scan[1])
            msgs += [(self._tf_ch, tf), (self._scan_ch, ls)]
        self._final = msgs
        self.serve(self.linger)

    def serve(self, seconds: float | None) -> None:
        """Keep serving the last map for ``seconds`` (None: until Ctrl-C), sending it again
        at ``hz`` so that a client that connects late receives it."""
        self._check_open()
        what = "until Ctrl-C" if seconds is None else f"for {seconds:g} s (or until Ctrl-C)"
        self._say(f"serving the final map on {self.url} {what}")
        end = math.inf if seconds is None else time.monotonic() + seconds
        step = min(0.1, 1.0 / self.hz)
        nxt = time.monotonic()
        try:
            while True:
                now = time.monotonic()
                if now >= end:
                    break
                if now >= nxt:
                    for ch, msg in self._final:
                        if self._wanted(ch):
                            ch.log(msg)
                    nxt = now + 1.0 / self.hz
                time.sleep(max(0.0, min(step, end - now)))
        except KeyboardInterrupt:
            log.info("live map: stopped by Ctrl-C")

    def _close_record(self) -> None:
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            writer.close()
            with open(self._tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.chmod(self._tmp, 0o666 & ~current_umask())  # as a file written in place
            os.replace(self._tmp, self.record)
        except OSError as exc:
            self._cleanup_record()
            raise PotmapError(f"cannot write the recording {self.record}: "
                              f"{exc.strerror or exc}") from exc
        self._tmp = None
        log.info("wrote the recording %s", self.record)

    def _cleanup_record(self) -> None:
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None

    def _stop_server(self) -> None:
        if self._server is not None:
            server, self._server = self._server, None
            server.stop()
            # the SDK closes its listening socket a few milliseconds after stop() returns:
            # wait for it, so that the port is free when close() returns
            _wait_port_free(self.host, self.port)

    def close(self) -> None:
        """Stop the server; an unfinished recording is deleted (``record`` left as it was)."""
        if not getattr(self, "_open", False):
            self._stop_server()
            return
        self._open = False
        try:
            if self._writer is not None:
                writer, self._writer = self._writer, None
                writer.close()
        finally:
            self._cleanup_record()
            self._stop_server()

    def __enter__(self) -> LiveMap:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if getattr(self, "_open", False) else "closed"
        return f"LiveMap({self.url if hasattr(self, 'port') else '?'}, {state}, " \
               f"{self.n_scans} scans, {self.n_maps} maps)"
