"""The command line's progress: one line per step (spinner or bar, elapsed time), no source
tags, errors on their own line, aligned tables."""

import re

from typer.testing import CliRunner

import potmap.api
from potmap.cli import app
from potmap.errors import ValidationError
from potmap.experiments.demo import DemoResult

runner = CliRunner()

STAGES = ["simulate the towns", "build the dictionary", "POT: transfer", "figures"]


def _fake_demo(fail: bool = False):
    def run_demo(out, *, quick=False, seed=0, stage=None, progress=None):
        for name in STAGES:
            stage(name)
            if name == "POT: transfer":
                for i in range(7):
                    progress("POT", i + 1, 7)
            if fail and name == "figures":
                raise ValidationError("figure_cells must be >= 1000, got 3")
        return DemoResult(str(out), f"{out}/report.md", f"{out}/metrics.json",
                          f"{out}/kernel_map.npz", f"{out}/atoms.npz", {},
                          {"POT": {"auc": 0.93, "nll": 0.21, "acc": 0.94},
                           "RePOT + fill": {"auc": 0.99, "nll": 0.0885, "acc": 0.98},
                           "kNN floor": {"auc": 0.989, "nll": 0.0956, "acc": 0.96}})
    return run_demo


def test_demo_steps_and_table(monkeypatch, tmp_path):
    monkeypatch.setattr(potmap.api, "run_demo", _fake_demo())
    r = runner.invoke(app, ["demo", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    for name in STAGES:  # one line each, ticked, with its elapsed time
        (line,) = [x for x in lines if name in x]
        assert line.startswith("✓") and re.search(r"\d:\d\d:\d\d$", line), line
    (pot,) = [x for x in lines if "POT: transfer" in x]
    assert "7/7" in pot
    assert ".py:" not in r.stderr  # no source tags
    rows = [x for x in r.stdout.splitlines() if x.split() and x.split()[0] in
            ("model", "POT", "RePOT", "kNN")]
    assert len(rows) == 4
    # aligned: every column ends at the same place in every row
    ends = [[m.end() for m in re.finditer(r"\S+(?= |$)", row)][-3:] for row in rows]
    assert all(e == ends[0] for e in ends), rows
    assert "0.0885" in r.stdout


def test_demo_error_on_its_own_line(monkeypatch, tmp_path):
    monkeypatch.setattr(potmap.api, "run_demo", _fake_demo(fail=True))
    r = runner.invoke(app, ["demo", "--out", str(tmp_path)])
    assert r.exit_code == 2
    err = [x for x in r.stderr.splitlines() if x.strip()]
    # the steps that ended keep their lines; the one that failed gives way to the error
    assert err[-1] == "error: figure_cells must be >= 1000, got 3"
    assert [x.split()[0] for x in err[:-1]] == ["✓"] * 3
    assert not any("figures" in x for x in err[:-1])


def _step_line(stderr: str, text: str) -> str:
    (line,) = [x for x in stderr.splitlines() if text in x]
    assert line.startswith("✓") and re.search(r"\d:\d\d:\d\d$", line), line
    return line


def test_experiment_steps_follow_its_log(monkeypatch, tmp_path):
    import logging

    from potmap.experiments.common import ExperimentResult

    def run_experiment(name, out, *, tiny=False):
        log = logging.getLogger("potmap.experiments.fake")
        log.info("seed 0: fit BHM")
        log.warning("something to know")
        log.info("seed 1: fit BHM")
        return ExperimentResult(name, str(out), [], "| a |\n|---|")

    monkeypatch.setattr(potmap.api, "run_experiment", run_experiment)
    r = runner.invoke(app, ["experiment", "intra-inter", "--out", str(tmp_path), "--tiny"])
    assert r.exit_code == 0, r.output
    for text in ("experiment intra-inter (tiny)", "seed 0: fit BHM", "seed 1: fit BHM"):
        _step_line(r.stderr, text)
    assert "WARNING potmap.experiments.fake: something to know" in r.stderr
    # the experiments' loggers are as they were
    assert logging.getLogger("potmap.experiments").level == logging.NOTSET
    assert logging.getLogger("potmap.experiments").propagate


def test_atoms_build_and_plot_show_their_steps(tmp_path):
    scans, model = tmp_path / "s.npz", tmp_path / "m.npz"
    for args in (["simulate", "--world", "indoor", "--scans", "8", "--beams", "90",
                  "--out", str(scans)],
                 ["fit", str(scans), "--out", str(model), "--hinge-spacing", "0.5"]):
        assert runner.invoke(app, args).exit_code == 0
    r = runner.invoke(app, ["atoms", "build", str(scans), "--source-model", "bhm",
                            "--n-atoms", "2", "--out", str(tmp_path / "a.npz")])
    assert r.exit_code == 0, r.output
    _step_line(r.stderr, "load s.npz")
    _step_line(r.stderr, "fit bhm where atoms need it; build the atoms")
    r = runner.invoke(app, ["plot", str(model), "--out", str(tmp_path / "m.png")])
    assert r.exit_code == 0, r.output
    _step_line(r.stderr, "plot m.npz")
