"""Foxglove output: the recorded map (``export --format foxglove``) and the live server
(``fit --live``, ``transfer --live``), read back with the ``mcap`` reader and a WebSocket client.

Messages are decoded from the protobuf schema that travels with them (a small wire-format
reader below), so the test checks the schema as much as the values.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

fg = pytest.importorskip("foxglove")
mcap_reader = pytest.importorskip("mcap.reader")
try:  # the WebSocket client of the live tests (potmap[dev])
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
except ImportError:
    connect = None
needs_client = pytest.mark.skipif(connect is None, reason="needs the websockets package")

from typer.testing import CliRunner  # noqa: E402

from potmap.api import fit_dataset, transfer_dataset  # noqa: E402
from potmap.cli import app  # noqa: E402
from potmap.errors import PotmapError, ValidationError  # noqa: E402
from potmap.export import export_map, foxglove_layout  # noqa: E402
from potmap.export.foxglove_live import LiveMap, check_live_options  # noqa: E402
from potmap.io import save_scans  # noqa: E402
from potmap.models import load_model  # noqa: E402
from potmap.models.pipeline import map_scans  # noqa: E402
from potmap.sim import simulate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


# ---------------------------------------------------------------------- protobuf reading
def _varint(b: bytes, i: int) -> tuple[int, int]:
    r = s = 0
    while True:
        c = b[i]
        i += 1
        r |= (c & 0x7F) << s
        s += 7
        if c < 0x80:
            return r, i


def _wire(b: bytes):
    """``(field number, wire type, value)`` of every field of a protobuf message."""
    i, out = 0, []
    while i < len(b):
        key, i = _varint(b, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(b, i)
        elif wt == 1:
            v, i = b[i:i + 8], i + 8
        elif wt == 5:
            v, i = b[i:i + 4], i + 4
        elif wt == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        else:
            raise ValueError(f"wire type {wt}")
        out.append((num, wt, v))
    return out


def _descriptors(schema_data: bytes) -> dict:
    """``{".pkg.Message": {number: (name, type, type_name, repeated)}}`` of a FileDescriptorSet."""
    msgs = {}
    for num, _, fdp in _wire(schema_data):
        assert num == 1
        fields = _wire(fdp)
        pkg = next((v.decode() for n, _, v in fields if n == 2), "")
        for n, _, dp in fields:
            if n != 4:
                continue
            d = _wire(dp)
            name = next(v.decode() for k, _, v in d if k == 1)
            table = {}
            for k, _, fp in d:
                if k == 2:
                    f = {a: v for a, _, v in _wire(fp)}
                    table[f[3]] = (f[1].decode(), f[5], f.get(6, b"").decode(), f.get(4) == 3)
            msgs[f".{pkg}.{name}" if pkg else f".{name}"] = table
    return msgs


def _decode(desc: dict, type_name: str, payload: bytes) -> dict:
    out: dict = {}
    table = desc[type_name]
    for num, wt, v in _wire(payload):
        name, ftype, tname, repeated = table[num]
        if repeated and wt == 2 and ftype in (1, 2):  # packed doubles / floats
            out.setdefault(name, []).extend(struct.unpack(f"<{len(v) // (8 if ftype == 1 else 4)}"
                                                          f"{'d' if ftype == 1 else 'f'}", v))
            continue
        if ftype == 1:        # double
            val = struct.unpack("<d", v)[0]
        elif ftype == 2:      # float
            val = struct.unpack("<f", v)[0]
        elif ftype == 7:      # fixed32
            val = struct.unpack("<I", v)[0]
        elif ftype in (3, 4, 5, 13, 14):  # int64, uint64, int32, uint32, enum
            val = v
        elif ftype == 9:
            val = v.decode()
        elif ftype == 12:
            val = bytes(v)
        elif ftype == 11:
            val = _decode(desc, tname, v)
        else:
            raise ValueError(f"field type {ftype}")
        if repeated:
            out.setdefault(name, []).append(val)
        else:
            out[name] = val
    return out


def decode(schema_name: str, schema_data: bytes, payload: bytes) -> dict:
    return _decode(_descriptors(schema_data), "." + schema_name, payload)


def grid_arrays(grid: dict) -> tuple[dict, np.ndarray]:
    """The fields of a decoded ``foxglove.Grid`` as ``{name: (rows, cols) array}``, and the
    ``(rows * cols, 2)`` cell centres, from the grid's own pose, cell size and strides."""
    cols, row, cell = grid["column_count"], grid["row_stride"], grid["cell_stride"]
    data = grid["data"]
    rows = len(data) // row
    assert rows * row == len(data) and row == cols * cell
    out = {}
    for f in grid["fields"]:
        assert f.get("type") == 7  # FLOAT32
        off = f.get("offset", 0)
        a = np.ndarray((rows, cols), dtype="<f4", buffer=data, offset=off, strides=(row, cell))
        out[f["name"]] = a.copy()
    pos = grid["pose"].get("position", {})
    ox, oy = pos.get("x", 0.0), pos.get("y", 0.0)
    sx, sy = grid["cell_size"]["x"], grid["cell_size"]["y"]
    gx, gy = np.meshgrid(ox + (np.arange(cols) + 0.5) * sx, oy + (np.arange(rows) + 0.5) * sy)
    return out, np.column_stack([gx.ravel(), gy.ravel()])


def assert_grid_is_the_models(grid: dict, model) -> None:
    fields, centres = grid_arrays(grid)
    assert list(fields) == ["p_occupied", "std"]
    p, sd = model.predict_std(centres)
    np.testing.assert_allclose(fields["p_occupied"].ravel(), p.astype(np.float32), rtol=1e-6,
                               atol=1e-7)
    np.testing.assert_allclose(fields["std"].ravel(), sd.astype(np.float32), rtol=1e-6,
                               atol=1e-7)


def read_mcap(path) -> list[tuple]:
    with open(path, "rb") as fh:
        return [(s, c, m) for s, c, m in mcap_reader.make_reader(fh).iter_messages()]


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def scans():
    return simulate("indoor", n_scans=12, n_beams=120, seed=0)


@pytest.fixture(scope="module")
def model(scans):
    return fit_dataset(scans, "bhm", params={"hinge_spacing": 0.5})


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int) -> bool:
    """Whether a server could listen on the port now (connections of the stopped server in
    TIME_WAIT do not count: servers bind with SO_REUSEADDR)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


# ---------------------------------------------------------------------- recorded
def test_export_foxglove_reads_back_as_the_models_grid(model, tmp_path):
    files = export_map(model, tmp_path / "map", "foxglove", resolution=0.25)
    assert files == [tmp_path / "map.mcap"]
    assert [p.name for p in tmp_path.iterdir()] == ["map.mcap"]  # no temporary file left
    msgs = read_mcap(files[0])
    by_topic = {c.topic: (s, c, m) for s, c, m in msgs}
    assert sorted(by_topic) == ["/map_grid", "/map_kernels"] and len(msgs) == 2
    s, c, m = by_topic["/map_grid"]
    assert (s.name, s.encoding, c.message_encoding) == ("foxglove.Grid", "protobuf", "protobuf")
    grid = decode(s.name, s.data, m.data)
    assert grid["frame_id"] == "map"
    assert [f["name"] for f in grid["fields"]] == ["p_occupied", "std"]
    assert [f.get("offset", 0) for f in grid["fields"]] == [0, 4] and grid["cell_stride"] == 8
    assert grid["cell_size"] == {"x": 0.25, "y": 0.25}
    fields, _ = grid_arrays(grid)
    from potmap.export import rasterize

    r = rasterize(model, resolution=0.25)
    assert fields["p_occupied"].shape == r.probability.shape
    assert grid["pose"]["position"]["x"] == r.origin[0]
    assert grid["pose"]["position"]["y"] == r.origin[1]
    assert_grid_is_the_models(grid, model)
    # the uncertainty is a layer of its own, not a copy of the probability
    assert not np.allclose(fields["std"], fields["p_occupied"])
    # the kernels: one point per kernel at its hinge
    s, c, m = by_topic["/map_kernels"]
    cloud = decode(s.name, s.data, m.data)
    km = model.to_kernel_map()
    names = [f["name"] for f in cloud["fields"]]
    assert names == ["x", "y", "z", "weight_mean", "weight_std", "lengthscale"]
    pts = np.frombuffer(cloud["data"], "<f4").reshape(-1, len(names))
    assert pts.shape[0] == len(km)
    np.testing.assert_array_equal(pts[:, :2], km.hinges.astype(np.float32))
    np.testing.assert_array_equal(pts[:, 3], km.weight_mean.astype(np.float32))


def test_a_real_logs_map_reads_back_from_export_foxglove(shared_data, tmp_path):
    """A map of a real log (the first 60 scans of the FHW museum log), through the CLI: the
    file holds the model's probability and std on the grid, as Foxglove would show them."""
    log = shared_data / "radish-carmen-2d" / "fhw-corrected.log.gz"
    if not log.exists():
        pytest.skip(f"{log} not found")
    from potmap.io import load

    data = save_scans(tmp_path / "fhw.npz", load(log)[:60])
    r = runner.invoke(app, ["fit", str(data), "--out", str(tmp_path / "m.npz")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["export", str(tmp_path / "m.npz"), "--format", "foxglove",
                            "--out", str(tmp_path / "map")])
    assert r.exit_code == 0, r.output
    (s, c, m), = [x for x in read_mcap(tmp_path / "map.mcap") if x[1].topic == "/map_grid"]
    grid = decode(s.name, s.data, m.data)
    assert_grid_is_the_models(grid, load_model(tmp_path / "m.npz"))
    fields, _ = grid_arrays(grid)
    p = fields["p_occupied"]
    assert p.size > 10_000 and (p > 0.65).any() and (p < 0.35).any()  # walls and free space
    assert np.nanmax(fields["std"]) > np.nanmin(fields["std"])


def test_cli_export_foxglove_and_mcap_are_different_formats(model, tmp_path):
    path = model.save(tmp_path / "m.npz")
    r = runner.invoke(app, ["export", str(path), "--format", "foxglove", "--out",
                            str(tmp_path / "fox"), "--resolution", "0.5"])
    assert r.exit_code == 0, r.output
    (s, c, m), = [x for x in read_mcap(tmp_path / "fox.mcap") if x[1].topic == "/map_grid"]
    assert_grid_is_the_models(decode(s.name, s.data, m.data), model)


def test_a_failed_export_leaves_the_old_file(model, tmp_path, monkeypatch):
    out = tmp_path / "map.mcap"
    out.write_bytes(b"old")

    def broken(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fg, "open_mcap", broken)
    with pytest.raises(PotmapError, match="No space left"):
        export_map(model, out, "foxglove", resolution=0.5)
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.mcap"]


def test_without_the_extra_the_error_names_the_install(model, scans, tmp_path, monkeypatch):
    data = save_scans(tmp_path / "s.npz", scans)
    for name in ("foxglove", "foxglove.channels", "foxglove.messages"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(PotmapError, match=r"pip install 'potmap\[foxglove\]'"):
        export_map(model, tmp_path / "m", "foxglove")
    with pytest.raises(PotmapError, match=r"pip install 'potmap\[foxglove\]'"):
        LiveMap(port=0)
    path = model.save(tmp_path / "m.npz")
    r = runner.invoke(app, ["export", str(path), "--format", "foxglove", "--out",
                            str(tmp_path / "x")])
    assert r.exit_code == 2 and "potmap[foxglove]" in r.output
    r = runner.invoke(app, ["fit", str(data), "--out", str(tmp_path / "y.npz"), "--live"])
    assert r.exit_code == 2 and "potmap[foxglove]" in r.output
    # said before any data is read: a missing dataset is not what it complains about
    for cmd in (["fit", str(tmp_path / "missing.npz")],
                ["transfer", str(tmp_path / "missing.npz"), "--atoms", str(path)]):
        r = runner.invoke(app, [*cmd, "--out", str(tmp_path / "y.npz"), "--live"])
        assert r.exit_code == 2 and "pip install 'potmap[foxglove]'" in r.output, r.output
        assert "missing.npz" not in r.output
    r = runner.invoke(app, ["export", str(tmp_path / "missing.npz"), "--format", "foxglove",
                            "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "pip install 'potmap[foxglove]'" in r.output, r.output
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "y.npz").exists()


def test_the_shipped_layout_is_the_generated_one():
    shipped = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    assert shipped == json.loads(foxglove_layout())
    panels = [it["content"] for it in shipped["content"]["items"]]
    fields = [p["config"]["topics"]["/map_grid"]["colorField"] for p in panels]
    assert fields == ["p_occupied", "std"]
    assert all(p["panelType"] == "ThreeDee" for p in panels)


# ---------------------------------------------------------------------- live: bad input
@pytest.mark.parametrize("hz", [0, -1, float("nan"), float("inf"), "fast"])
def test_bad_live_hz_is_refused(hz):
    with pytest.raises(ValidationError, match="hz must"):
        check_live_options(hz=hz)


def test_bad_port_record_and_options_without_live(tmp_path, scans):
    with pytest.raises(ValidationError, match="port must"):
        check_live_options(port=70000)
    with pytest.raises(ValidationError, match="record=.* is a folder"):
        LiveMap(port=0, record=tmp_path)
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    with pytest.raises(PotmapError, match="cannot write the recording"):
        LiveMap(port=0, record=blocker / "run.mcap")
    data = save_scans(tmp_path / "s.npz", scans)
    t0 = time.monotonic()
    for args, msg in ((["--live", "--live-hz", "nan"], "--live-hz must be finite"),
                      (["--live", "--live-hz", "0"], "--live-hz must be > 0, got 0"),
                      (["--live", "--live-linger", "-1"], "--live-linger must be >= 0"),
                      (["--live", "--port", "70000"], "--port must be in 0..65535"),
                      (["--live", "--record", str(tmp_path)], f"--record={str(tmp_path)!r}"),
                      (["--live", "--record", str(blocker / "r.mcap")], "cannot write"),
                      (["--port", "9000"], "--port apply with --live")):
        r = runner.invoke(app, ["fit", str(data), "--out", str(tmp_path / "m.npz"), *args])
        assert r.exit_code == 2, r.output
        assert msg in r.output and "Traceback" not in r.output
    assert not (tmp_path / "m.npz").exists()
    assert time.monotonic() - t0 < 60


def test_ctrl_c_during_the_fit_stops_the_server_and_leaves_no_recording(scans, tmp_path):
    threads0 = set(threading.enumerate())
    port = free_port()

    def interrupt(done, total):
        if done == 4:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        fit_dataset(scans, "bhm", progress=interrupt,
                    live={"port": port, "hz": 100.0, "record": tmp_path / "run.mcap"})
    assert list(tmp_path.iterdir()) == []  # no recording, no temporary file
    assert port_is_free(port)
    assert set(threading.enumerate()) <= threads0


def test_a_scan_with_dropped_beams_keeps_its_angles():
    """A LaserScan has evenly spaced beams: beams dropped from a scan (a bag's NaN readings)
    come back as NaN, and every remaining beam at its own angle."""
    from potmap.data import Scan
    from potmap.export.foxglove_live import _even_beams

    angles = np.linspace(-1.0, 1.0, 21)
    keep = np.ones(21, bool)
    keep[[3, 4, 10]] = False
    scan = Scan([1.0, 2.0, 0.5], angles[keep], np.arange(21.0)[keep] + 1.0, max_range=30.0)
    with LiveMap(port=0) as live:
        _, ls = live._scan_messages(scan)
    msg = decode("foxglove.LaserScan", ls.get_schema().data, ls.encode())
    r = np.array(msg["ranges"])
    assert r.size == 21 and np.isnan(r[[3, 4, 10]]).all()
    assert np.isclose(msg["start_angle"], -1.0) and np.isclose(msg["end_angle"], 1.0)
    step = (msg["end_angle"] - msg["start_angle"]) / (r.size - 1)
    at = msg["start_angle"] + step * np.flatnonzero(~np.isnan(r))
    np.testing.assert_allclose(at, angles[keep], atol=1e-9)
    np.testing.assert_array_equal(r[~np.isnan(r)], np.arange(21.0)[keep] + 1.0)
    # evenly spaced beams are sent as they are
    s, e, same = _even_beams(angles, np.ones(21))
    assert (s, e) == (-1.0, 1.0) and same.size == 21


class SlowModel:
    """A model whose prediction costs 10 microseconds a cell."""

    def __init__(self, inner, cost: float = 10e-6) -> None:
        self.inner, self.cost, self.cells = inner, cost, []

    def bounds(self):
        return self.inner.bounds()

    def predict_std(self, X):
        self.cells.append(len(X))
        time.sleep(self.cost * len(X))
        return self.inner.predict_std(X)


def _live_maps(model, scans, tmp_path, cost: float) -> tuple[list[int], list[float]]:
    """The cells of each map, and the seconds of the live ones after the first, of 4 live maps
    and the final one of a model whose prediction costs ``cost`` seconds a cell."""
    slow = SlowModel(model.to_kernel_map(), cost)
    with LiveMap(port=0, hz=0.5, linger=0, record=tmp_path / f"r{cost}.mcap") as live:
        for i, scan in enumerate(scans):
            live.publish_scan(i, scan)
        spent = []
        for _ in range(4):
            t0 = time.monotonic()
            live.publish_map(slow, force=True)
            spent.append(time.monotonic() - t0)
            time.sleep(0.05)
        live.finish(slow)
    return slow.cells, spent[1:]


def test_a_slow_prediction_makes_coarser_live_maps_not_a_slower_fit(model, scans, tmp_path):
    cells, spent = _live_maps(model, scans, tmp_path, 10e-6)
    first, *later, final = cells
    assert first <= 11_000  # about 10,000 at most before the cost of a cell is known
    # then each map takes about 5 % of the time between two maps (2 s at 0.5 Hz) ...
    assert max(spent) < 0.05 * 2.0 * 1.5, spent
    # ... and the final map has the full resolution
    assert final > 5 * max(later), cells
    # a costlier prediction: coarser live maps, in the same time
    slow_cells, slow_spent = _live_maps(model, scans, tmp_path, 50e-6)
    assert max(slow_cells[1:-1]) < min(later), (slow_cells, cells)
    assert max(slow_spent) < 0.05 * 2.0 * 1.5, slow_spent
    assert slow_cells[-1] == final


def test_the_port_is_free_as_soon_as_the_live_map_is_closed():
    for _ in range(20):  # the SDK's server lets its socket go a little after stop()
        with LiveMap(port=0) as live:
            port = live.port
            assert not port_is_free(port)
        assert port_is_free(port)


def test_a_port_in_use_is_a_clear_error(tmp_path, scans):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        with pytest.raises(PotmapError, match=f"port={port} is in use"):
            LiveMap(port=port, record=tmp_path / "run.mcap")
        assert list(tmp_path.iterdir()) == []  # the recording's temporary file is gone
        data = save_scans(tmp_path / "s.npz", scans)
        r = runner.invoke(app, ["fit", str(data), "--out", str(tmp_path / "m.npz"), "--live",
                                "--port", str(port)])
        assert r.exit_code == 2 and f"port={port} is in use" in r.output
        assert not (tmp_path / "m.npz").exists()
        # found before the data is loaded
        r = runner.invoke(app, ["fit", str(tmp_path / "missing.npz"), "--out",
                                str(tmp_path / "m.npz"), "--live", "--port", str(port)])
        assert r.exit_code == 2 and f"port={port} is in use" in r.output, r.output


# ---------------------------------------------------------------------- live: the server
#: the Foxglove WebSocket protocol: ``foxglove.websocket.v1``, which foxglove-sdk 0.30 serves
#: as ``foxglove.sdk.v1`` (the same messages)
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


class Client(threading.Thread):
    """A Foxglove WebSocket client: subscribes to every channel it is advertised and
    keeps the decoded Grids, until ``stop`` or ``timeout`` seconds."""

    def __init__(self, port: int, timeout: float = 60.0) -> None:
        super().__init__(daemon=True)
        self.port, self.timeout = port, timeout
        self.channels: dict[int, dict] = {}
        self.received: dict[str, int] = {}
        self.grids: list[dict] = []
        self.subprotocol = None
        self.connected = threading.Event()
        self.stop = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        end = time.monotonic() + self.timeout
        try:
            while time.monotonic() < end and not self.stop.is_set():
                try:
                    with connect(f"ws://127.0.0.1:{self.port}", open_timeout=2,
                                 subprotocols=SUBPROTOCOLS, max_size=None) as ws:
                        self._session(ws, end)
                    return
                except OSError:
                    time.sleep(0.1)
        except BaseException as exc:  # reported by the test
            self.error = exc

    def _session(self, ws, end: float) -> None:
        self.subprotocol = ws.subprotocol
        self.connected.set()
        subs: dict[int, int] = {}
        while time.monotonic() < end and not self.stop.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the server stopped
                return
            if isinstance(msg, str):
                op = json.loads(msg)
                if op.get("op") == "advertise":
                    new = []
                    for ch in op["channels"]:
                        self.channels[ch["id"]] = ch
                        sid = len(subs) + 1
                        subs[sid] = ch["id"]
                        new.append({"id": sid, "channelId": ch["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            assert msg[0] == 1  # message data: opcode, subscription id, log time, payload
            sid, = struct.unpack_from("<I", msg, 1)
            ch = self.channels[subs[sid]]
            self.received[ch["topic"]] = self.received.get(ch["topic"], 0) + 1
            if ch["topic"] == "/map_grid":
                schema = base64.b64decode(ch["schema"])
                self.grids.append(decode(ch["schemaName"], schema, bytes(msg[13:])))


@needs_client
def test_live_fit_serves_scans_poses_and_the_growing_map(scans, tmp_path):
    threads0 = set(threading.enumerate())
    port = free_port()
    client = Client(port)
    with LiveMap(port=port, hz=50.0, linger=0.5, record=tmp_path / "run.mcap") as live:
        assert live.port == port
        client.start()
        assert client.connected.wait(30)
        end = time.monotonic() + 30
        while not live._grid_ch.has_sinks() and time.monotonic() < end:
            time.sleep(0.05)
        from potmap.models import BayesianHilbertMap

        est = BayesianHilbertMap(area=scans.bounds(), hinge_spacing=0.5)
        seen = []

        def slow(done, total):  # scans that take a while, so that maps fall between them
            seen.append(done)
            time.sleep(0.15)

        map_scans(est, scans, progress=live.scan_hook(est, scans, slow), random_state=0)
        n_during = live.n_maps
        live.finish(est)
    client.stop.set()
    client.join(10)
    assert client.error is None, client.error
    assert client.subprotocol in SUBPROTOCOLS
    schemas = {c["topic"]: c["schemaName"] for c in client.channels.values()}
    assert {k: schemas[k] for k in ("/scan", "/tf", "/map_grid")} == {
        "/scan": "foxglove.LaserScan", "/tf": "foxglove.FrameTransform",
        "/map_grid": "foxglove.Grid"}
    assert all(c["encoding"] == "protobuf" for c in client.channels.values())
    assert seen == list(range(1, len(scans) + 1))
    assert client.received["/scan"] >= len(scans) and client.received["/tf"] >= len(scans)
    assert n_during >= 1 and len(client.grids) >= 2
    # the last grid is the final map; an earlier one covered less than the whole area
    assert_grid_is_the_models(client.grids[-1], est)
    first, _ = grid_arrays(client.grids[0])
    last, _ = grid_arrays(client.grids[-1])
    assert first["p_occupied"].size <= last["p_occupied"].size
    # the recording holds the same stream, and was moved into place
    topics = [c.topic for _, c, _ in read_mcap(tmp_path / "run.mcap")]
    assert topics.count("/scan") >= len(scans) and topics.count("/map_grid") >= 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    from potmap.io.atomic import current_umask

    assert (tmp_path / "run.mcap").stat().st_mode & 0o777 == 0o666 & ~current_umask()
    # stopped cleanly: the port is free, no thread is left
    assert port_is_free(port)
    assert set(threading.enumerate()) <= threads0


@needs_client
def test_cli_fit_live_serves_then_lingers_then_exits(scans, tmp_path):
    data = save_scans(tmp_path / "s.npz", scans)
    port = free_port()
    client = Client(port, timeout=120)
    client.start()
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "potmap.cli", "fit", str(data), "--out", str(tmp_path / "m.npz"),
         "--hinge-spacing", "0.5", "--live", "--port", str(port), "--live-hz", "10",
         "--live-linger", "3"], capture_output=True, text=True, timeout=180,
        env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    wall = time.monotonic() - t0
    client.stop.set()
    client.join(10)
    assert proc.returncode == 0, proc.stderr
    assert "serving the final map" in proc.stderr and f"127.0.0.1:{port}" in proc.stderr
    assert wall >= 3  # it kept serving for --live-linger
    assert client.error is None, client.error
    assert {"/scan", "/tf", "/map_grid"} <= {c["topic"] for c in client.channels.values()}
    assert client.grids, client.received
    assert_grid_is_the_models(client.grids[-1], load_model(tmp_path / "m.npz"))
    assert port_is_free(port)


def test_live_abhm_sends_each_regions_map_as_it_completes(scans, tmp_path):
    params = {"n_steps": 30, "region_size": 6.0, "border": 2.0}
    m = fit_dataset(scans, "abhm", live={"port": 0, "linger": 0, "record": tmp_path / "a"},
                    params=params)
    assert len(m.tiles_) >= 3
    msgs = read_mcap(tmp_path / "a.mcap")
    assert [c.topic for _, c, _ in msgs].count("/scan") == len(scans)
    grids = [decode(s.name, s.data, g.data) for s, c, g in msgs if c.topic == "/map_grid"]
    # one map per fitted region (the regions so far, joined), then the final map
    assert len(grids) == len(m.tiles_) + 1
    from potmap.models.abhm import ObjectiveConfig, fit_abhm_scans

    partial = []  # the same fit called directly (its options as the estimator's config)
    fit_abhm_scans(scans, random_state=0, on_region=lambda d, t, km: partial.append(km),
                   objective=ObjectiveConfig(n_steps=30), region_size=6.0, border=2.0)
    assert len(partial) == len(m.tiles_)
    for grid, km in zip(grids[:-1], partial, strict=True):
        assert_grid_is_the_models(grid, km)
    # every region changes the map (ABHM's background first, corrected region by region)
    _, centres = grid_arrays(grids[-1])
    p = [km.predict_std(centres)[0] for km in partial]
    assert all(not np.allclose(a, b) for a, b in zip(p, p[1:], strict=False))
    assert_grid_is_the_models(grids[-1], m)


def test_live_transfer_records_its_stream(town_transfer, tmp_path):
    atoms, target = town_transfer
    res = transfer_dataset(target, atoms, live={"port": 0, "linger": 0, "hz": 1000.0,
                                                "record": tmp_path / "t.mcap"})
    msgs = read_mcap(tmp_path / "t.mcap")
    topics = [c.topic for _, c, _ in msgs]
    assert topics.count("/scan") == len(target) == topics.count("/tf")
    grids = [decode(s.name, s.data, x.data) for s, c, x in msgs if c.topic == "/map_grid"]
    assert len(grids) >= 2  # the transported map so far, then the final one
    assert_grid_is_the_models(grids[-1], res.kernel_map)


@needs_client
def test_cli_fit_live_saves_first_then_serves_until_ctrl_c(scans, tmp_path):
    """Without --live-linger the final map is served until Ctrl-C; the model is on disk
    before that, and Ctrl-C ends the command cleanly (exit 0, the port free)."""
    data = save_scans(tmp_path / "s.npz", scans)
    out = tmp_path / "m.npz"
    port = free_port()
    client = Client(port, timeout=120)
    client.start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "potmap.cli", "fit", str(data), "--out", str(out),
         "--hinge-spacing", "0.5", "--live", "--port", str(port)],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    lines: list[str] = []
    serving = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if "serving the final map" in line:
                serving.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert serving.wait(120), "".join(lines)
        assert "until Ctrl-C" in "".join(lines)
        assert out.exists()  # saved before the linger
        end = time.monotonic() + 30
        while not client.grids and time.monotonic() < end:
            time.sleep(0.1)
        time.sleep(1.0)
        assert proc.poll() is None  # still serving
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    client.stop.set()
    client.join(10)
    reader.join(10)
    assert proc.returncode == 0, "".join(lines)
    assert f"wrote {out}" in stdout and "Traceback" not in "".join(lines)
    assert client.error is None, client.error
    assert client.grids
    assert_grid_is_the_models(client.grids[-1], load_model(out))
    assert port_is_free(port)


def test_cli_transfer_live_records_and_writes_the_map(town_transfer, tmp_path):
    atoms, target = town_transfer
    apath = atoms.save(tmp_path / "atoms.npz")
    data = save_scans(tmp_path / "t.npz", target)
    r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out",
                            str(tmp_path / "km.npz"), "--live", "--port", "0", "--live-hz",
                            "1000", "--live-linger", "0", "--record", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    km = load_model(tmp_path / "km.npz")
    msgs = read_mcap(tmp_path / "run.mcap")
    assert [c.topic for _, c, _ in msgs].count("/scan") == len(target)
    grids = [decode(s.name, s.data, x.data) for s, c, x in msgs if c.topic == "/map_grid"]
    assert_grid_is_the_models(grids[-1], km)
    for args, msg in ((["--live", "--live-hz", "-2"], "hz must be"),
                      (["--live", "--record", str(tmp_path / "km.npz" / "r.mcap")],
                       "cannot write"),
                      (["--live-linger", "3"], "--live-linger apply with --live")):
        r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out",
                                str(tmp_path / "km2.npz"), *args])
        assert r.exit_code == 2 and msg in r.output, r.output
    assert not (tmp_path / "km2.npz").exists()
