"""The command line, end to end, through typer's runner."""

import json

import numpy as np
from typer.testing import CliRunner

from potmap.cli import app
from potmap.io import load_scans
from potmap.models import BayesianHilbertMap, load_model

runner = CliRunner()


def test_simulate_fit_evaluate_plot_info(tmp_path):
    scans = tmp_path / "indoor.npz"
    r = runner.invoke(app, ["simulate", "--world", "indoor", "--scans", "25", "--seed", "3",
                            "--out", str(scans)])
    assert r.exit_code == 0, r.output
    assert len(load_scans(scans)) == 25

    model = tmp_path / "m.npz"
    r = runner.invoke(app, ["fit", str(scans), "--model", "bhm", "--out", str(model),
                            "--hinge-spacing", "0.3"])
    assert r.exit_code == 0, r.output
    m = load_model(model)
    assert isinstance(m, BayesianHilbertMap) and m.n_scans_ == 25 and m.hinge_spacing == 0.3

    r = runner.invoke(app, ["evaluate", str(scans), "--model", "bhm", "--protocol", "beams",
                            "--seed", "1", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("model", "protocol", "seed", "acc", "auc", "nll", "n_train", "n_test",
                "fit_ms_per_scan", "query_us_per_point"):
        assert key in d
    assert d["model"] == "bhm" and d["seed"] == 1 and d["auc"] > 0.9

    png = tmp_path / "m.png"
    r = runner.invoke(app, ["plot", str(model), "--out", str(png)])
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    r = runner.invoke(app, ["info", str(model)])
    assert r.exit_code == 0
    info = json.loads(r.stdout)
    assert info["kind"] == "bhm" and info["n_scans"] == 25

    wpng = tmp_path / "w.png"
    r = runner.invoke(app, ["plot-world", str(scans), "--out", str(wpng)])
    assert r.exit_code == 0, r.output
    assert wpng.stat().st_size > 1000


def test_cli_errors_are_clear(tmp_path):
    bad = tmp_path / "x.txt"
    bad.write_text("hello")
    r = runner.invoke(app, ["evaluate", str(bad)])
    assert r.exit_code == 2 and "error:" in r.output and "x.txt" in r.output
    r = runner.invoke(app, ["info", str(bad)])
    assert r.exit_code == 2 and "not a potmap model file" in r.output
    r = runner.invoke(app, ["simulate", "--world", "mars", "--out", str(tmp_path / "s.npz")])
    assert r.exit_code == 2 and "mars" in r.output
    assert not (tmp_path / "s.npz").exists()


def test_demo_smoke(tmp_path):
    """The demo pipeline end to end on a tiny configuration: files exist, metrics are sane."""
    from potmap.experiments.demo import DemoConfig, run_demo

    out = tmp_path / "demo"
    cfg = DemoConfig(source_scans=20, target_scans=4, n_beams=120, source_model="bhm",
                     abhm_target=True)
    stages, steps = [], []
    res = run_demo(out, config=cfg, stage=stages.append,
                   progress=lambda name, done, total: steps.append((stages[-1], name, done,
                                                                     total)))
    # the figures report their progress, up to every figure
    figures = [(d, t) for s, n, d, t in steps if s == "figures"]
    assert figures == [(i, 8) for i in range(1, 9)]
    assert stages[-1] == "figures" and len(stages) == len(set(stages))
    for name in ("report.md", "metrics.json", "kernel_map.npz", "kernel_map_fill.npz",
                 "atoms.npz", "town2_world.png", "pot_kernels.png", "pot_map.png",
                 "repot_map.png", "repot_fill_map.png", "bhm_map.png", "abhm_map.png",
                 "coupling.png"):
        assert (out / name).exists(), name
    metrics = json.loads((out / "metrics.json").read_text())
    for model in ("POT", "RePOT", "RePOT + fill", "BHM", "ABHM"):
        m = metrics["models"][model]
        assert 0.5 < m["auc"] <= 1.0 and 0 < m["nll"] < 1.0 and 0.5 < m["acc"] <= 1.0, model
    assert metrics["models"]["RePOT"]["auc"] >= metrics["models"]["POT"]["auc"] - 0.02
    report = (out / "report.md").read_text()
    assert "| RePOT |" in report
    # the report names every model that does not beat the floor, and only those
    floor = metrics["models"]["kNN floor"]
    below = [k for k, m in metrics["models"].items() if k != "kNN floor"
             and not (m["auc"] >= floor["auc"] and m["nll"] <= floor["nll"])]
    for model in metrics["models"]:
        if model == "kNN floor":
            continue
        (line,) = [x for x in report.splitlines() if x.startswith(f"- **{model}** ")]
        assert ("is below the kNN floor" in line) == (model in below), line
        assert ("beats the kNN floor" in line) == (model not in below), line
    km = load_model(out / "kernel_map.npz")
    assert np.isfinite(km.predict_proba(np.array([[0.0, 0.0]]))).all()
    assert res.report.endswith("report.md")


def test_export_pgm(tmp_path):
    scans = tmp_path / "s.npz"
    assert runner.invoke(app, ["simulate", "--world", "indoor", "--scans", "10", "--out",
                               str(scans)]).exit_code == 0
    model = tmp_path / "m.npz"
    assert runner.invoke(app, ["fit", str(scans), "--out", str(model)]).exit_code == 0
    r = runner.invoke(app, ["export", str(model), "--format", "pgm", "--out",
                            str(tmp_path / "ros"), "--resolution", "0.1"])
    assert r.exit_code == 0, r.output
    from potmap.export import read_ros_map

    grid, res, origin = read_ros_map(tmp_path / "ros.yaml")
    assert res == 0.1 and (grid == 100).any() and (grid == 0).any() and (grid == -1).any()
    r = runner.invoke(app, ["export", str(model), "--format", "jpeg", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "jpeg" in r.output


def test_fit_free_range_reaches_the_map(tmp_path):
    from conftest import no_return_scans
    from potmap.data import ScanSequence
    from potmap.io import save_scans

    scans = tmp_path / "s.npz"
    save_scans(scans, ScanSequence(no_return_scans(4)))
    far = np.array([[0.0, 14.0], [2.0, 15.0]])  # out along the beams without a return
    p = {}
    for fr in (None, "6"):
        out = tmp_path / f"m{fr}.npz"
        args = ["fit", str(scans), "--out", str(out)] + ([] if fr is None else
                                                          ["--free-range", fr])
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
        p[fr] = load_model(out).predict_proba(far)[:, 1]
    assert (p[None] < 0.3).all() and (p["6"] > p[None] + 0.15).all()
    r = runner.invoke(app, ["fit", str(scans), "--out", str(tmp_path / "x.npz"),
                            "--free-range", "-2"])
    assert r.exit_code != 0 and "free_range" in r.output


def test_fit_abhm_refuses_an_option_it_does_not_take(tmp_path):
    scans = tmp_path / "s.npz"
    assert runner.invoke(app, ["simulate", "--world", "indoor", "--scans", "3", "--seed", "0",
                               "--out", str(scans)]).exit_code == 0
    r = runner.invoke(app, ["fit", str(scans), "--model", "abhm", "--out",
                            str(tmp_path / "a.npz"), "--prior-var", "5"])
    assert r.exit_code == 2 and "--model abhm does not take --prior-var" in r.output
    assert "prior_weight_std" in r.output and not (tmp_path / "a.npz").exists()
