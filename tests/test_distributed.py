"""Distributed parameter transport: equal to serial, lost workers, resume, faults, CLI."""

from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from potmap.cli import app
from potmap.errors import PotmapError, ValidationError
from potmap.io import save_scans
from potmap.mapping import TileStore
from potmap.mapping import distributed as dist
from potmap.mapping.distributed import aggregate_store, distributed_transfer
from potmap.models import KernelMap
from potmap.sim import simulate
from potmap.transport import (
    AggregatorConfig,
    CouplingConfig,
    HingeMapConfig,
    KeyframeConfig,
    OnlineRePOT,
    ParameterTransport,
    RankingConfig,
    SectorConfig,
    build_atoms,
    transfer,
)

# cheap transport settings (about 4x faster than the defaults; the code paths are the same)
CHEAP = dict(ranking=RankingConfig(n_rotations=3, rank_hits=50, rank_free=20),
             coupling=CouplingConfig(hq_samples=200, hq_tol=1e-3),
             hinge_map=HingeMapConfig(oos_points="hits"), sectors=SectorConfig(n_sectors=3))
N_SCANS = 10


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """One intra-op thread (as the workers use): on a loaded 2-core machine torch's OpenMP
    threads wait for each other and a solve is many times slower."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def atoms():
    src = simulate("town1", n_scans=40, n_beams=180, seed=0)
    return build_atoms([src], n_atoms=6, source_model="bhm", hinge_spacing=1.0)


@pytest.fixture(scope="module")
def target():
    return simulate("town2", n_scans=N_SCANS, n_beams=360, seed=1)


@pytest.fixture(scope="module")
def serial(atoms, target) -> KernelMap:
    return transfer(target, atoms, **CHEAP)


@pytest.fixture(scope="module")
def per_scan_counts(atoms, target) -> np.ndarray:
    pt = ParameterTransport(atoms, **CHEAP).prepare()
    return np.array([len(pt.transfer_scan(s, i)) for i, s in enumerate(target)])


def assert_same_map(a: KernelMap, b: KernelMap) -> None:
    """Exactly the same kernels, in the same order, with the same metadata."""
    assert len(a) == len(b)
    for name in ("hinges", "gammas", "weight_mean", "weight_var"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.bias_mean, a.bias_var, a.cutoff) == (b.bias_mean, b.bias_var, b.cutoff)
    assert sorted(a.extra) == sorted(b.extra)
    for k in a.extra:
        np.testing.assert_array_equal(a.extra[k], b.extra[k], err_msg=k)


def journal_counts(store: TileStore) -> np.ndarray:
    scans = store.to_kernel_map().extra["scan"].astype(int)
    return np.bincount(scans, minlength=N_SCANS)


def test_per_scan_result_does_not_depend_on_the_scans_before(atoms, target):
    a = ParameterTransport(atoms, random_state=3, **CHEAP).prepare()
    b = ParameterTransport(atoms, random_state=3, **CHEAP).prepare()
    for i in (0, 1, 2):
        a.transfer_scan(target[i], i)
    assert_same_map(a.transfer_scan(target[5], 5), b.transfer_scan(target[5], 5))


def test_sync_equals_serial_for_any_batch_size(atoms, target, serial):
    seen = []
    res = distributed_transfer(target, atoms, scheduler="sync", batch_size=3,
                               progress=lambda d, t: seen.append((d, t)), **CHEAP)
    assert_same_map(res.kernel_map, serial)
    assert res.complete and res.n_done == N_SCANS and res.n_batches == 4 and res.retries == 0
    assert res.scan_ids.tolist() == list(range(N_SCANS))
    assert res.ms_per_scan.shape == (N_SCANS,) and (res.ms_per_scan > 0).all()
    assert seen == [(3, N_SCANS), (6, N_SCANS), (9, N_SCANS), (10, N_SCANS)]
    assert not dist._CACHE  # the run's transports are dropped at the end


def test_local_thread_cluster_equals_serial(atoms, target, serial):
    pytest.importorskip("distributed")
    order = []
    res = distributed_transfer(target, atoms, scheduler="local", n_workers=2, batch_size=2,
                               on_scan=lambda i, s, km: order.append(i), **CHEAP)
    assert_same_map(res.kernel_map, serial)
    assert res.n_workers == 2 and res.scheduler == "local" and res.scans_per_s > 0
    assert order == list(range(N_SCANS))  # reduced in scan order, whatever finished first


@pytest.mark.slow
def test_killed_worker_loses_no_scan(atoms, target, serial, per_scan_counts, tmp_path):
    distributed = pytest.importorskip("distributed")
    import dask

    # a worker that dies fails its tasks at once (KilledWorker): potmap resubmits them
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                     host="127.0.0.1", dashboard_address=None,
                                     scheduler_kwargs={"dashboard_address": ":0"}) as cluster, \
            distributed.Client(cluster) as client:
        killed = []

        def kill_one(done, total):
            # kill a worker that is busy with a task (an idle one would test nothing)
            if killed or done >= total:
                return
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    victim = busy[0]
                    pid = client.run(os.getpid, workers=[victim])[victim]
                    os.kill(pid, 9)
                    killed.append(victim)
                    return
                time.sleep(0.005)

        # through the scheduler's tcp:// address, as for a cluster started elsewhere
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        res = distributed_transfer(target, atoms, scheduler=address, batch_size=2,
                                   tiles=tmp_path / "t", progress=kill_one, **CHEAP)
    assert killed and res.complete and res.retries >= 1
    assert res.scan_ids.tolist() == list(range(N_SCANS))
    # every scan's kernels are in the journal exactly once
    assert res.tiles.done_scans() == frozenset(range(N_SCANS))
    np.testing.assert_array_equal(journal_counts(res.tiles), per_scan_counts)
    assert_same_map(res.kernel_map, serial)


def test_resume_after_max_batches_and_after_an_interrupt(atoms, target, serial,
                                                         per_scan_counts, tmp_path):
    path = tmp_path / "journal"
    first = distributed_transfer(target, atoms, scheduler="sync", tiles=path, batch_size=3,
                                 max_batches=2, **CHEAP)
    assert not first.complete and first.n_done == 6
    assert TileStore(path).done_scans() == frozenset(range(6))
    # an interrupt (Ctrl-C in the progress bar) after one more batch
    calls = []

    def interrupt(done, total):
        calls.append(done)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        distributed_transfer(target, atoms, scheduler="sync", tiles=path, batch_size=3,
                             progress=interrupt, **CHEAP)
    assert calls == [9] and TileStore(path).done_scans() == frozenset(range(9))
    redone = []
    last = distributed_transfer(target, atoms, scheduler="sync", tiles=path, batch_size=3,
                                on_scan=lambda i, s, km: redone.append(i), **CHEAP)
    assert redone == [9] and last.n_skipped == 9 and last.n_done == 1 and last.complete
    np.testing.assert_array_equal(journal_counts(last.tiles), per_scan_counts)  # no duplicate
    assert_same_map(last.kernel_map, serial)
    # nothing left to do
    again = distributed_transfer(target, atoms, scheduler="sync", tiles=path, **CHEAP)
    assert again.n_done == 0 and again.n_skipped == N_SCANS
    assert_same_map(again.kernel_map, serial)


def test_resume_refuses_another_target_or_parameters(atoms, target, tmp_path):
    path = tmp_path / "journal"
    distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path, **CHEAP)
    with pytest.raises(ValidationError, match="another target"):
        distributed_transfer(simulate("town2", n_scans=4, n_beams=360, seed=7), atoms,
                             scheduler="sync", tiles=path, **CHEAP)
    with pytest.raises(ValidationError, match="another transport parameters"):
        distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path,
                             **{**CHEAP, "coupling": CouplingConfig(hq_samples=300, hq_tol=1e-3)})
    with pytest.raises(ValidationError, match="another random_state"):
        distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path, random_state=1,
                             **CHEAP)
    # a record of an earlier release that named settings at their defaults resumes
    rec_path = path / "transfer.json"
    rec = json.loads(rec_path.read_text())
    rec["params"] = {**rec["params"], "rank_keep": "8", "warm_start": "False", "calibrate": "None"}
    rec_path.write_text(json.dumps(rec))
    again = distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path, **CHEAP)
    assert again.n_skipped == 4 and again.n_done == 0
    # but not one that named a setting at another value
    rec["params"]["rank_keep"] = "4"
    rec_path.write_text(json.dumps(rec))
    with pytest.raises(ValidationError, match="another transport parameters"):
        distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path, **CHEAP)
    # a store written by hand (no transfer record) is not taken for a transfer journal
    other = TileStore(tmp_path / "other")
    other.add(KernelMap([[0.0, 0.0]], [1.0], [1.0], [1.0], extra={"scan": [0]}), scan_ids=[0])
    with pytest.raises(ValidationError, match="not written by distributed_transfer"):
        distributed_transfer(target[:4], atoms, scheduler="sync", tiles=other, **CHEAP)


def test_a_journal_of_an_earlier_release_resumes_only_at_its_relative_eps(atoms, target,
                                                                          tmp_path):
    from potmap.transport.config import legacy_coupling

    path = tmp_path / "journal"
    distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path, **CHEAP)
    rec_path = path / "transfer.json"
    rec = json.loads(rec_path.read_text())
    assert rec["version"] == 2
    # the record an earlier release wrote: version 1, its coupling eps relative and unnamed
    rec_path.write_text(json.dumps({**rec, "version": 1}))
    with pytest.raises(ValidationError, match=r"another transport parameters.*an earlier "
                                              r"release.*eps_units='max-cost'"):
        distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path, **CHEAP)
    old = {**CHEAP, "coupling": legacy_coupling(CHEAP["coupling"])}
    again = distributed_transfer(target[:4], atoms, scheduler="sync", tiles=path, **old)
    assert again.n_skipped == 4 and again.n_done == 0


def test_fused_map_tile_by_tile_equals_the_map_in_memory(atoms, target, serial, tmp_path):
    res = distributed_transfer(target, atoms, scheduler="sync", tiles=tmp_path / "j",
                               tile_size=20.0, aggregate=False, **CHEAP)
    assert res.kernel_map is None
    # the fusion cell the transport used (half the hinge spacing)
    delta = ParameterTransport(atoms, **CHEAP).prepare().fusion_cell_
    fused = aggregate_store(res.tiles, delta=delta, out=tmp_path / "fused")
    assert isinstance(fused, TileStore) and fused.n_kernels == len(serial)
    assert fused.done_scans() == frozenset(range(N_SCANS))
    rng = np.random.default_rng(0)
    lo, hi = serial.hinges.min(0), serial.hinges.max(0)
    X = np.vstack([rng.uniform(lo, hi, (3000, 2)), serial.hinges[::5]])
    m0, v0 = serial.predict_logit(X)
    m1, v1 = fused.predict_logit(X)
    np.testing.assert_allclose(m1, m0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(v1, v0, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValidationError, match="whole multiple of delta"):
        aggregate_store(res.tiles, delta=0.3, out=tmp_path / "f2")
    with pytest.raises(ValidationError, match="aggregation='fuse'"):
        aggregate_store(res.tiles, aggregation="concat", out=tmp_path / "f3")


def test_full_disk_during_a_commit_leaves_the_last_batch(atoms, target, serial, tmp_path,
                                                         monkeypatch):
    path = tmp_path / "journal"
    real = os.replace
    armed = []

    def replace(src, dst, *a, **k):
        if armed and os.path.basename(dst) == "manifest.json":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(PotmapError, match="No space left on device.*unchanged"):
        distributed_transfer(target, atoms, scheduler="sync", tiles=path, batch_size=5,
                             progress=lambda d, t: armed.append(d), **CHEAP)
    monkeypatch.setattr(os, "replace", real)
    store = TileStore(path)
    assert store.done_scans() == frozenset(range(5))          # batch 0 only, complete
    assert not [p for p in path.rglob("*.tmp")]
    # the failed commit's new tile files were removed: every file is the manifest's
    assert {f"tiles/{p.name}" for p in (path / "tiles").iterdir()} == {
        t.file for t in store.tiles()}
    res = distributed_transfer(target, atoms, scheduler="sync", tiles=path, batch_size=5,
                               **CHEAP)
    assert res.n_skipped == 5 and res.complete
    assert_same_map(res.kernel_map, serial)
    # a tile store that cannot be created: clear error, nothing left behind
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    with pytest.raises(PotmapError, match="cannot create the tile store"):
        distributed_transfer(target[:2], atoms, scheduler="sync", tiles=blocker / "store",
                             **CHEAP)


def test_unreachable_scheduler_fails_fast(atoms, target):
    pytest.importorskip("distributed")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(PotmapError, match=rf"cannot connect.*127.0.0.1:{port}.*2 s"):
        distributed_transfer(target[:2], atoms, scheduler=f"tcp://127.0.0.1:{port}",
                             connect_timeout=2, **CHEAP)


def test_scheduler_without_workers_fails_fast(atoms, target):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=0, processes=True, host="127.0.0.1",
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": ":0"}) as cluster:
        with pytest.raises(PotmapError, match="has no workers after connect_timeout=1 s"):
            distributed_transfer(target[:2], atoms, scheduler=cluster.scheduler_address,
                                 connect_timeout=1, **CHEAP)


def test_bad_arguments_are_validation_errors(atoms, target, tmp_path):
    for bad in ("foo", "tcp://localhost", "tcp://h:0", "tcp://h:70000", "http://h:1", 5, None):
        with pytest.raises(ValidationError, match="scheduler must be one of"):
            distributed_transfer(target[:2], atoms, scheduler=bad)
    for kw, name in ((dict(n_workers=0), "n_workers"), (dict(batch_size=0), "batch_size"),
                     (dict(max_batches=0), "max_batches"), (dict(max_retries=-1), "max_retries"),
                     (dict(connect_timeout=0), "connect_timeout"),
                     (dict(ranking=RankingConfig(warm_start=True)), "warm_start"), (dict(tiles=5), "tiles"),
                     (dict(random_state="x"), "random_state"), (dict(coupling=CouplingConfig(hq_eps=0.0)), "coupling.hq_eps"),
                     (dict(aggregator=AggregatorConfig(aggregation="mean")), "aggregator.aggregation")):
        with pytest.raises(ValidationError, match=name):
            distributed_transfer(target[:2], atoms, scheduler="sync", **kw)
    with pytest.raises(ValidationError, match="no scans"):
        distributed_transfer([], atoms, scheduler="sync")
    assert not (tmp_path / "x").exists()


def test_missing_dask_extra_is_a_clear_error(atoms, target, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(PotmapError, match=r"pip install 'potmap\[distributed\]'"):
        distributed_transfer(target[:2], atoms, scheduler="local", **CHEAP)
    # "sync" does not need it
    res = distributed_transfer(target[:2], atoms, scheduler="sync", **CHEAP)
    assert res.n_done == 2


def test_importing_potmap_imports_neither_dask_nor_rerun():
    code = ("import sys, potmap, potmap.api, potmap.cli, potmap.mapping.distributed, "
            "potmap.rerun_log\n"
            "bad = sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed', "
            "'rerun'})\nprint(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_cli_transfer_scheduler_tiles_resume(atoms, target, tmp_path):
    data = tmp_path / "town2.npz"
    save_scans(data, target[:3])
    apath = atoms.save(tmp_path / "atoms.npz")
    runner = CliRunner()
    plain = tmp_path / "plain.npz"
    r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(plain)])
    assert r.exit_code == 0, r.output
    out = tmp_path / "map.npz"
    tiles = tmp_path / "tiles"
    args = ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
            "--scheduler", "sync", "--tiles", str(tiles), "--batch-size", "2",
            "--tile-size", "25"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "transferred 3 scans (0 already" in r.output
    assert TileStore(tiles).tile_size == 25.0
    assert_same_map(KernelMap.load(out), KernelMap.load(plain))   # same as without --scheduler
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "--resume" in r.output and "3 transferred scans" in r.output
    r = runner.invoke(app, [*args, "--resume"])
    assert r.exit_code == 0 and "transferred 0 scans (3 already" in r.output, r.output
    assert_same_map(KernelMap.load(out), KernelMap.load(plain))
    r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
                            "--scheduler", "cluster"])
    assert r.exit_code == 2 and "scheduler must be one of" in r.output
    r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
                            "--resume"])
    assert r.exit_code == 2 and "resume=True needs tiles" in r.output


def test_cli_transfer_refine_with_fill(atoms, target, tmp_path):
    data = tmp_path / "town2.npz"
    save_scans(data, target[:3])
    apath = atoms.save(tmp_path / "atoms.npz")
    runner = CliRunner()
    maps = {}
    for name, extra in (("plain", []), ("fill", ["--fill-spacing", "2.0"])):
        out = tmp_path / f"{name}.npz"
        r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
                                "--refine", "batch", *extra])
        assert r.exit_code == 0, r.output
        maps[name] = KernelMap.load(out)
    fill = maps["fill"]
    assert len(fill) > len(maps["plain"]) and fill.extra["fill"].sum() == len(fill) - len(
        maps["plain"])
    # the same through the Dask path
    out = tmp_path / "sync.npz"
    r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
                            "--refine", "batch", "--fill-spacing", "2.0", "--scheduler", "sync"])
    assert r.exit_code == 0, r.output
    assert len(KernelMap.load(out)) == len(fill)
    for refine in ("none", "online"):   # fill_spacing belongs to the batch refinement
        r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
                                "--refine", refine, "--fill-spacing", "2.0"])
        assert r.exit_code == 2 and "refine='batch'" in r.output, r.output
    r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
                            "--refine", "always"])
    assert r.exit_code == 2 and "refine must be one of" in r.output
    # --refine online: a lattice map, the same serial, through Dask sync and as the function
    online = {}
    for name, extra in (("serial", []), ("sync", ["--scheduler", "sync"])):
        out = tmp_path / f"online-{name}.npz"
        r = runner.invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out", str(out),
                                "--refine", "online", *extra])
        assert r.exit_code == 0, r.output
        online[name] = KernelMap.load(out)
    assert len(online["serial"]) > 0 and np.isfinite(online["serial"].weight_mean).all()
    assert "fill" not in online["serial"].extra
    _same_map(online["serial"], online["sync"])
    _same_map(online["serial"], transfer(target[:3], atoms, refine="online"))


def _same_map(a: KernelMap, b: KernelMap) -> None:
    assert len(a) == len(b) > 0
    for name in ("hinges", "gammas", "weight_mean", "weight_var"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("refine", ["none", "online", "batch"])
def test_serial_transfer_equals_dask_sync_and_local(atoms, target, refine):
    """One transfer code path: the serial function, the synchronous scheduler and a thread
    cluster give the same map for the same seed, for POT and both refinements (online RePOT
    draws scan i's points from (seed, 31, i) whatever ran before)."""
    scans = target[:6]
    kw = dict(CHEAP, random_state=5, refine=refine)
    serial = transfer(scans, atoms, **kw)
    sync = distributed_transfer(scans, atoms, scheduler="sync", batch_size=2, **kw)
    local = distributed_transfer(scans, atoms, scheduler="local", n_workers=2, batch_size=1,
                                 **kw)
    _same_map(serial, sync.kernel_map)
    _same_map(serial, local.kernel_map)
    assert sync.refined is (refine != "none")
    if refine == "online":
        # the serial class: OnlineRePOT.fit on its own transport settings gives the same map
        rp = OnlineRePOT(atoms, random_state=5, transport_params=CHEAP).fit(scans)
        _same_map(serial, rp.to_kernel_map())


def test_keyframes_by_scan_are_decided_in_the_client(atoms, target):
    """Keyframes by scan depend on the scans before, but only through their hits: the
    client decides them in scan order, so serial and Dask agree and skip the same scans."""
    scans = target[:6]
    kw = dict(CHEAP, keyframes=KeyframeConfig(keyframe_novelty=0.6), random_state=2)
    serial = transfer(scans, atoms, **kw)
    res = distributed_transfer(scans, atoms, scheduler="local", n_workers=2, batch_size=2, **kw)
    _same_map(serial, res.kernel_map)
    pt = ParameterTransport(atoms, random_state=2, **{k: v for k, v in kw.items()
                                                      if k != "random_state"}).fit(scans)
    assert 0 < pt.n_transported_ < len(scans)       # some scans were skipped
    _same_map(serial, pt.kernel_map_)               # the sequential transport agrees
    with pytest.raises(ValidationError, match="keyframe_unit='sector'"):
        transfer(scans, atoms, keyframes=KeyframeConfig(keyframe_novelty=0.5,
                                                         keyframe_unit="sector"))
    with pytest.raises(ValidationError, match="refine must be one of"):
        transfer(scans, atoms, refine="sometimes")
