"""What the live Foxglove stream (``potmap fit --live``) adds to a fit's time per scan.

Fits BHM on one log scan by scan (:func:`potmap.api.fit_dataset`, as ``potmap fit`` does) twice
in one run, side by side: without a stream, and with :class:`potmap.export.foxglove_live.LiveMap`
serving the scans, the poses and the growing map at ``--live-hz`` (default 2, the CLI's) to a
WebSocket client on 127.0.0.1 that subscribes to every channel (``websockets``, in
``potmap[dev]``; without it the stream goes to an MCAP recording instead, so that maps are still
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
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _logs import load_log  # noqa: E402


class _Subscriber(threading.Thread):
    """A Foxglove WebSocket client that subscribes to every channel and counts messages."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.messages = 0
        self.maps = 0
        self.stop = threading.Event()
        self.subscribed = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        try:
            with connect(f"ws://127.0.0.1:{self.port}", open_timeout=10, max_size=None,
                         subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"]) as ws:
                n_subs, grid_subs = 0, set()
                while not self.stop.is_set():
                    try:
                        msg = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    except ConnectionClosed:
                        return
                    if isinstance(msg, str):
                        op = json.loads(msg)
                        if op.get("op") == "advertise":
                            subs = [{"id": n_subs + k + 1, "channelId": ch["id"]}
                                    for k, ch in enumerate(op["channels"])]
                            grid_subs |= {s["id"] for s, ch in zip(subs, op["channels"],
                                                                     strict=True)
                                          if ch["topic"] == "/map_grid"}
                            n_subs += len(subs)
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                            if n_subs >= 3:
                                self.subscribed.set()
                    else:
                        self.messages += 1
                        self.maps += int.from_bytes(msg[1:5], "little") in grid_subs
        except BaseException as exc:  # reported by the run
            self.error = exc
            self.subscribed.set()


def _have_websockets() -> bool:
    try:
        import websockets.sync.client  # noqa: F401
    except ImportError:
        return False
    return True


def _fit(scans, params: dict, live: dict | None, sink: str) -> dict:
    from potmap.api import fit_dataset

    stamps: list[float] = []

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
                    port = int(msg.rsplit(":", 1)[1])
                    client = _Subscriber(port)
                    client.start()
                    if not client.subscribed.wait(30) or client.error is not None:
                        raise RuntimeError(f"the client did not subscribe: {client.error}")
            live["notify"] = started
    t0 = time.perf_counter()
    est = fit_dataset(scans, "bhm", params=params, progress=progress, live=live,
                      random_state=0)
    wall = time.perf_counter() - t0
    if client is not None:
        client.stop.set()
        client.join(10)
        info["messages_received"] = client.messages
        info["maps_received"] = client.maps
    n = len(stamps)
    per_scan = (stamps[-1] - stamps[0]) / (n - 1) if n > 1 else float("nan")
    return {"ms_per_scan": 1e3 * per_scan, "wall_s": wall, "n_scans": n,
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
    args = ap.parse_args(argv)

    import torch

    from potmap.sim import simulate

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
    print(f"{'run':6s} {'ms/scan':>9s} {'wall s':>8s} {'messages':>9s} {'maps':>5s}")
    for k, v in runs.items():
        shown = []
        for key in ("messages_received", "maps_received"):
            got = [x.get(key) for x in v]
            shown.append("-" if got[0] is None else str(int(np.median(got))))
        print(f"{k:6s} {med[k]:9.2f} {np.median([x['wall_s'] for x in v]):8.2f} "
              f"{shown[0]:>9s} {shown[1]:>5s}")
    print(f"overhead of the live stream: {overhead:+.1f} % per scan (target: at most +20 %)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
