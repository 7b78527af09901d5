"""What the live Foxglove stream (``potmap fit --live``) adds to a fit's time per scan.

Fits BHM on one log scan by scan (:func:`potmap.api.fit_dataset`, as ``potmap fit`` does) twice
in one run, side by side: without a stream, and with :class:`potmap.export.foxglove_live.LiveMap`
serving the scans, the poses and the growing map at ``--live-hz`` (default 2, the CLI's) to a
WebSocket client on 127.0.0.1, in a process of its own as the Foxglove app would be, that
subscribes to every channel (``websockets``, in ``potmap[dev]``; without it the stream goes to an MCAP recording instead, so that maps are still
made). ``--repeats`` alternates the two.

The time per scan is taken between the first and the last scan's progress call, so the server's
start-up, the final map and the linger are excluded (the linger is 0 here). The overhead is
``live / plain - 1`` of the median time per scan.

Default log: the first 900 scans of ``freiburg-079`` from the shared data
(``POTMAP_SHARED_DATA``); when it is absent, 900 simulated ``indoor`` scans. ``--tiny``: 40
simulated scans (seconds).

Usage::

    python benchmarks/foxglove_live.py                   # 900 scans of freiburg-079
    python benchmarks/foxglove_live.py --tiny --json out.json

``--json`` writes ``{"log": ..., "n_scans": ..., "runs": {"plain": {...}, "live": {...}},
"overhead_pct": ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _logs import load_log  # noqa: E402


def _subscribe(port: int) -> None:
    """The client (run in a process of its own, as the Foxglove app would be): subscribe to
    every channel, print ``subscribed`` once it has the three, then count messages until the
    server stops, and print the counts as JSON."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    counts = {"messages": 0, "maps": 0}
    with connect(f"ws://127.0.0.1:{port}", open_timeout=10, max_size=None,
                 subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"]) as ws:
        n_subs, grid_subs, told = 0, set(), False
        while True:
            try:
                msg = ws.recv(timeout=60)
            except (TimeoutError, ConnectionClosed):
                break
            if isinstance(msg, str):
                op = json.loads(msg)
                if op.get("op") == "advertise":
                    subs = [{"id": n_subs + k + 1, "channelId": ch["id"]}
                            for k, ch in enumerate(op["channels"])]
                    n_subs += len(subs)
                    grid_subs |= {sub["id"] for sub, ch in zip(subs, op["channels"], strict=True)
                                  if ch["topic"] == "/map_grid"}
                    try:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    except ConnectionClosed:  # the server stopped as it advertised
                        break
                    if n_subs >= 3 and not told:
                        told = True
                        time.sleep(0.2)  # the subscriptions reach the server
                        print("subscribed", flush=True)
            else:
                counts["messages"] += 1
                counts["maps"] += int.from_bytes(msg[1:5], "little") in grid_subs
    print(json.dumps(counts), flush=True)


class _Subscriber:
    """The client process of a live run."""

    def __init__(self, port: int) -> None:
        self.proc = subprocess.Popen([sys.executable, __file__, "--subscribe", str(port)],
                                     stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()  # blocks until subscribed (or the client failed)
        if line.strip() != "subscribed":
            self.proc.kill()
            raise RuntimeError(f"the client did not subscribe (it said {line!r})")

    def counts(self) -> dict:
        out, _ = self.proc.communicate(timeout=60)
        lines = out.strip().splitlines()
        if self.proc.returncode != 0 or not lines:
            raise RuntimeError(f"the client failed (exit {self.proc.returncode})")
        return json.loads(lines[-1])


def _have_websockets() -> bool:
    try:
        import websockets.sync.client  # noqa: F401
    except ImportError:
        return False
    return True


def _timed(cls, name: str, spent: list[float]) -> None:
    """Wrap ``cls.name`` so that the seconds spent in it add up in ``spent[0]``."""
    inner = getattr(cls, name)

    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            spent[0] += time.perf_counter() - t
    wrapper.inner = inner
    setattr(cls, name, wrapper)


def _fit(scans, params: dict, live: dict | None, sink: str) -> dict:
    from potmap.api import fit_dataset
    from potmap.export.foxglove_live import LiveMap

    stamps: list[float] = []
    spent = [0.0]

    def progress(done: int, total: int) -> None:
        stamps.append(time.perf_counter())

    info: dict = {}
    client = None
    if live is not None:
        live = dict(live)
        if sink == "websocket":
            def started(msg: str) -> None:  # the server is up: connect before the fit
                nonlocal client
                if client is None and msg.startswith("serving Foxglove on"):
                    client = _Subscriber(int(msg.rsplit(":", 1)[1]))
            live["notify"] = started
    if live is not None:  # the publisher's own time, at each scan
        for name in ("publish_scan", "publish_map"):
            _timed(LiveMap, name, spent)
    t0 = time.perf_counter()
    try:
        est = fit_dataset(scans, "bhm", params=params, progress=progress, live=live,
                          random_state=0)
    finally:
        for name in ("publish_scan", "publish_map"):
            if hasattr(getattr(LiveMap, name), "inner"):
                setattr(LiveMap, name, getattr(LiveMap, name).inner)
    wall = time.perf_counter() - t0
    if client is not None:  # the server has stopped, so the client has ended
        counts = client.counts()
        info["messages_received"] = counts["messages"]
        info["maps_received"] = counts["maps"]
    n = len(stamps)
    per_scan = (stamps[-1] - stamps[0]) / (n - 1) if n > 1 else float("nan")
    return {"ms_per_scan": 1e3 * per_scan, "wall_s": wall, "n_scans": n,
            "publish_ms_per_scan": 1e3 * spent[0] / max(n, 1) if live is not None else None,
            "n_kernels": int(len(est.to_kernel_map())), **info}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default="freiburg-079", help="shared log (default freiburg-079)")
    ap.add_argument("--scans", type=int, default=900, help="scans of the log (default 900)")
    ap.add_argument("--live-hz", type=float, default=2.0, help="maps per second (default 2)")
    ap.add_argument("--hinge-spacing", type=float, default=None, help="BHM hinge spacing [m]")
    ap.add_argument("--repeats", type=int, default=1, help="alternations plain / live")
    ap.add_argument("--tiny", action="store_true", help="40 simulated scans (seconds)")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument("--subscribe", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.subscribe is not None:
        _subscribe(args.subscribe)
        return {}

    import torch

    from potmap.sim import simulate

    try:
        import foxglove  # noqa: F401
    except ImportError:
        print("skip: the live stream needs potmap[foxglove] (pip install 'potmap[foxglove]')")
        return {}

    torch.set_num_threads(1)
    if args.tiny:
        name, scans = "indoor (simulated)", simulate("indoor", n_scans=40, n_beams=180, seed=0)
    else:
        scans = load_log(args.log, args.scans)
        name = f"{args.log} (first {args.scans})"
        if scans is None:
            print(f"{args.log} not found; using simulated indoor scans", file=sys.stderr)
            name = "indoor (simulated)"
            scans = simulate("indoor", n_scans=args.scans, n_beams=360, seed=0)
    params = {} if args.hinge_spacing is None else {"hinge_spacing": args.hinge_spacing}
    sink = "websocket" if _have_websockets() else "mcap recording"
    runs: dict[str, list[dict]] = {"plain": [], "live": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            runs["plain"].append(_fit(scans, params, None, sink))
            live = {"port": 0, "hz": args.live_hz, "linger": 0.0}
            if sink != "websocket":
                live["record"] = Path(tmp) / f"run{r}.mcap"
            runs["live"].append(_fit(scans, params, live, sink))
    med = {k: float(np.median([x["ms_per_scan"] for x in v])) for k, v in runs.items()}
    overhead = 100.0 * (med["live"] / med["plain"] - 1.0)
    out = {"log": name, "n_scans": len(scans), "live_hz": args.live_hz, "sink": sink,
           "repeats": args.repeats, "runs": runs, "ms_per_scan": med, "overhead_pct": overhead,
           "machine": {"python": platform.python_version(), "cpu": platform.processor(),
                       "cores": os.cpu_count(), "load": os.getloadavg()}}
    print(f"{name}: {len(scans)} scans, BHM, live stream at {args.live_hz:g} Hz to a {sink}")
    print(f"{'run':6s} {'ms/scan':>9s} {'publish ms/scan':>16s} {'wall s':>8s} "
          f"{'messages':>9s} {'maps':>5s}")
    for k, v in runs.items():
        shown = []
        for key in ("messages_received", "maps_received"):
            got = [x.get(key) for x in v]
            shown.append("-" if got[0] is None else str(int(np.median(got))))
        pub = [x["publish_ms_per_scan"] for x in v]
        pub_s = "-" if pub[0] is None else f"{np.median(pub):.3f}"
        print(f"{k:6s} {med[k]:9.2f} {pub_s:>16s} {np.median([x['wall_s'] for x in v]):8.2f} "
              f"{shown[0]:>9s} {shown[1]:>5s}")
    print(f"overhead of the live stream: {overhead:+.1f} % per scan (target: at most +20 %)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
