"""The ``instantaneous`` and ``per-time-unit`` experiments (tiny configurations) and their
helpers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from potmap.errors import ValidationError
from potmap.experiments import EXPERIMENTS, run_experiment
from potmap.experiments.common import (
    mean_sd,
    points_in_polygon,
    polygon_distance,
    summarise,
)
from potmap.experiments.instantaneous import moving_hits, vacated_free
from potmap.experiments.per_time_unit import match_budget


def _mean(cell: str) -> float:
    """The mean of a ``mean ± SD`` table cell."""
    return float(str(cell).split(" ± ")[0])


# ---------------------------------------------------------------------- registry
def test_registry_lists_the_new_experiments():
    assert {"instantaneous", "per-time-unit"} <= set(EXPERIMENTS)


def test_unknown_experiment_names_the_allowed_ones(tmp_path):
    with pytest.raises(ValidationError, match="per-time-unit.*got 'nope'"):
        run_experiment("nope", tmp_path)


def test_bad_targets_and_seeds_are_rejected(tmp_path):
    with pytest.raises(ValidationError, match="targets must be one of"):
        run_experiment("instantaneous", tmp_path, tiny=True, targets=("mars",))
    with pytest.raises(ValidationError, match="seeds"):
        run_experiment("per-time-unit", tmp_path, tiny=True, seeds=())


# ---------------------------------------------------------------------- helpers
def test_match_budget_picks_the_largest_time_within_budget():
    assert match_budget([5.0, 50.0, 99.0, 101.0], 100.0) == (2, True)
    assert match_budget([100.0], 100.0) == (0, True)     # equal is within
    assert match_budget([130.0, 110.0, 150.0], 100.0) == (1, False)
    with pytest.raises(ValidationError, match="times_ms"):
        match_budget([], 1.0)
    with pytest.raises(ValidationError, match="finite"):
        match_budget([1.0, float("nan")], 1.0)


def test_polygon_helpers_on_a_square():
    sq = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    rng = np.random.default_rng(0)
    P = rng.uniform(-1, 3, (500, 2))
    inside = points_in_polygon(P, sq)
    assert np.array_equal(inside, (P > 0).all(1) & (P < 2).all(1))
    d = polygon_distance(P, sq)
    # outside: distance to the box; inside: distance to the nearest side
    out = np.hypot(np.maximum(np.maximum(-P, P - 2), 0)[:, 0],
                   np.maximum(np.maximum(-P, P - 2), 0)[:, 1])
    ins = np.minimum(P, 2 - P).min(1)
    np.testing.assert_allclose(d, np.where(inside, ins, out), atol=1e-12)
    with pytest.raises(ValidationError, match="polygon"):
        polygon_distance(P, [[0, 0]])


def test_moving_and_vacated_masks():
    # one "agent", a unit square moving +x by 2 m per time step
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    outlines = [np.stack([sq + [2.0 * k, 0] for k in range(3)])]
    X = np.array([[4.0, 0.5],    # hit on the agent's outline at k=2
                  [10.0, 0.5],   # hit elsewhere
                  [0.5, 0.5],    # free, where the agent was at k=0
                  [4.5, 0.5],    # free, inside the agent now (not vacated)
                  [7.0, 7.0]])   # free, never touched
    y = np.array([1, 1, 0, 0, 0])
    assert moving_hits(outlines, 2, X, y, 0.1).tolist() == [True, False, False, False, False]
    assert vacated_free(outlines, 2, X, y).tolist() == [False, False, True, False, False]
    assert not vacated_free(outlines, 0, X, y).any()
    assert not moving_hits([], 2, X, y, 0.1).any()


def test_summarise_groups_and_formats():
    raw = [{"m": "a", "x": 1.0}, {"m": "b", "x": 3.0}, {"m": "a", "x": 2.0},
           {"m": "a", "x": float("nan")}]
    rows = summarise(raw, ["m"], ["x"], {"x": 1})
    assert [r["m"] for r in rows] == ["a", "b"]
    assert rows[0]["x"] == "1.5 ± 0.7" and rows[0]["n_seeds"] == 3
    assert rows[1]["x"] == "3.0"
    assert mean_sd([None, float("inf")]) == "n/a"


# ---------------------------------------------------------------------- tiny runs
def _check_files(res, name):
    exts = sorted(p.rsplit(".", 1)[1] for p in res.files)
    assert exts == ["json", "md", "png"]
    for p in res.files:
        with open(p, "rb") as fh:
            data = fh.read()
        assert len(data) > 100
        if p.endswith(".png"):
            assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 300_000
    md = open(next(p for p in res.files if p.endswith(".md")), encoding="utf-8").read()
    assert f"potmap experiment {name} --out results/ --tiny" in md
    return md, json.load(open(next(p for p in res.files if p.endswith(".json")),
                              encoding="utf-8"))


def test_instantaneous_tiny_dynamic_and_missing_kitti(tmp_path):
    res = run_experiment("instantaneous", tmp_path / "out", tiny=True,
                         data_dir=tmp_path / "no-data")
    md, js = _check_files(res, "instantaneous")
    # the real target is skipped cleanly, with a note in the table
    assert any("KITTI" in s and "not found" in s for s in res.skipped)
    assert "skipped: data not found" in md and "Skipped: KITTI" in md
    rows = {(r["atoms"], r["model"]): r for r in res.rows if r["n_seeds"]}
    models = {m for _, m in rows}
    assert {"POT (window 3)", "RePOT (window 3)", "BHM (window 3)", "POT (all scans)",
            "BHM (all scans)"} <= models
    for atoms in ("town1", "town2"):
        for m in ("POT (window 3)", "RePOT (window 3)"):
            r = rows[(atoms, m)]
            assert _mean(r["auc"]) > 0.75, (atoms, m, r)
            assert math.isfinite(_mean(r["nll"])) and _mean(r["nll"]) < 1.0
            assert 0.8 < _mean(r["acc"]) <= 1.0
        # refinement on the window's training beams helps on its own held-out beams
        assert _mean(rows[(atoms, "RePOT (window 3)")]["nll"]) < _mean(
            rows[(atoms, "POT (window 3)")]["nll"])
    assert _mean(rows[("—", "BHM (window 3)")]["auc"]) > 0.9
    # per-run details: moving agents were seen and scored; RePOT never saw a test beam
    runs = js["runs"]
    assert all(r["n_moving_hits"] > 0 and r["n_test"] > 500 for r in runs)
    assert all(0.0 <= r["p_moving"] <= 1.0 for r in runs)
    assert js["counts"]["repot_fits"] >= 2


@pytest.mark.shared_data
def test_instantaneous_tiny_kitti(tmp_path, shared_data):
    res = run_experiment("instantaneous", tmp_path, tiny=True, data_dir=shared_data,
                         targets=("kitti",))
    assert not res.skipped
    rows = {(r["atoms"], r["model"]): r for r in res.rows}
    assert all(r["target"].startswith("KITTI") for r in res.rows)
    for atoms in ("town1", "town2"):
        assert _mean(rows[(atoms, "POT (window 3)")]["auc"]) > 0.65
        assert _mean(rows[(atoms, "RePOT (window 3)")]["auc"]) > 0.85
        assert math.isfinite(_mean(rows[(atoms, "RePOT (window 3)")]["nll"]))
    # no moving-object ground truth on real data
    assert rows[("town1", "POT (window 3)")]["p_moving"] == "n/a"


def test_per_time_unit_tiny(tmp_path):
    res = run_experiment("per-time-unit", tmp_path, tiny=True)
    md, js = _check_files(res, "per-time-unit")
    rows = {r["model"]: r for r in res.rows}
    assert set(rows) == {"POT", "RePOT", "RePOT + fill", "ABHM", "BHM",
                         "BHM (defaults, unmatched)"}
    for m in ("POT", "RePOT", "RePOT + fill"):
        assert _mean(rows[m]["auc"]) > 0.75 and math.isfinite(_mean(rows[m]["nll"]))
    # filling the transport's gaps never makes the refined map worse
    assert _mean(rows["RePOT + fill"]["auc"]) >= _mean(rows["RePOT"]["auc"]) - 0.005
    for m in ("ABHM", "BHM"):
        assert _mean(rows[m]["auc"]) > 0.8 and math.isfinite(_mean(rows[m]["nll"]))
    # one calibrated choice per matched model (which one depends on measured wall-clock
    # times, so it is not asserted here; the rule itself is tested by
    # test_match_budget_picks_the_largest_time_within_budget)
    budget = js["budget_ms_per_scan"]
    assert budget > 0
    for model in ("BHM", "ABHM"):
        cal = [c for c in js["calibration"] if c["model"] == model]
        chosen = [c for c in cal if c["chosen"]]
        assert len(chosen) == 1 and chosen[0]["chosen"] in ("yes", "yes (over budget)")
        assert all(c["ms_per_scan"] > 0 for c in cal)
    # every row reports its measured time and its ratio to the budget
    for r in js["runs"]:
        assert r["ms_per_scan"] > 0
        assert r["budget_ratio"] == pytest.approx(r["ms_per_scan"] / budget)
    assert "Calibration sweep" in md and "Budget: POT's median adaptation time" in md


# ---------------------------------------------------------------------- transfer experiments
def test_intra_inter_tiny(tmp_path):
    res = run_experiment("intra-inter", tmp_path, tiny=True)
    md, js = _check_files(res, "intra-inter")
    rows = {(r["setting"], r["model"]): r for r in res.rows}
    for setting in ("intra (town1 -> town1)", "inter (town1 -> town2)"):
        for model in ("pot", "repot", "repot + fill", "bhm"):
            r = rows[(setting, model)]
            assert 0.6 < _mean(r["auc"]) <= 1.0 and math.isfinite(_mean(r["nll"])), (setting, model)
        # refining never hurts much, and filling the gaps never hurts either
        assert _mean(rows[(setting, "repot")]["auc"]) >= _mean(rows[(setting, "pot")]["auc"]) - 0.02
        assert (_mean(rows[(setting, "repot + fill")]["auc"])
                >= _mean(rows[(setting, "repot")]["auc"]) - 0.005)
    assert {r["row"] for r in js["runs"]} == {"pot", "repot", "repot + fill", "bhm"}


@pytest.mark.shared_data
def test_real_transfer_tiny(tmp_path, shared_data):
    res = run_experiment("real-transfer", tmp_path, tiny=True, data_dir=shared_data)
    md, js = _check_files(res, "real-transfer")
    models = {r["model"] for r in res.rows}
    assert {"pot", "repot", "bhm"} <= models
    for r in res.rows:
        assert 0.5 < _mean(r["auc"]) <= 1.0, r


@pytest.mark.shared_data
def test_carla_parity_matches_the_direct_computation(tmp_path, shared_data):
    res = run_experiment("carla-parity", tmp_path, tiny=True, data_dir=shared_data)
    assert len(res.rows) == 2 and not res.skipped
    for r in res.rows:
        # potmap's truncated predictive and the dense computation of the authors' rule agree
        assert abs(r["auc"] - r["auc_direct"]) < 2e-3 and r["max_abs_dp"] < 0.1, r
        assert 0.7 < r["auc"] < 0.95, r


def test_transfer_experiments_skip_cleanly_without_data(tmp_path):
    for name in ("real-transfer", "carla-parity"):
        res = run_experiment(name, tmp_path / name, tiny=True, data_dir=tmp_path / "absent")
        assert res.rows == [] and res.skipped, name
