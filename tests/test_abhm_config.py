"""ABHM's settings by config: flat = grouped, nested parameters, named errors, files of earlier
releases, and the flat option names of evaluate and the command line routed into the configs."""

import dataclasses
import json
import warnings
from contextlib import contextmanager

import numpy as np
import pytest
from typer.testing import CliRunner

from potmap.errors import ValidationError
from potmap.io.atomic import save_npz
from potmap.models.abhm import (
    NO_BACKGROUND,
    AutomorphingHilbertMap,
    FeatureConfig,
    ObjectiveConfig,
    PosteriorConfig,
    TiledABHM,
    flat_params,
    grouped_params,
    load,
)
from potmap.models.abhm.config import FLAT, params_from_json

pytestmark = pytest.mark.filterwarnings("ignore::potmap.errors.ConvergenceWarning")


def scene(n=400, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 4, (n, 2))
    return X, (np.abs(X[:, 0] - 2) < 0.25).astype(int)


GRID = np.random.default_rng(1).uniform(0, 4, (60, 2))
FLAT_KW = dict(hinge_spacing=0.7, prior_gamma_rate=0.05, n_steps=12, init_weights="zero")
GROUPED_KW = dict(features=FeatureConfig(hinge_spacing=0.7),
                  posterior=PosteriorConfig(prior_gamma_rate=0.05, init_weights="zero"),
                  objective=ObjectiveConfig(n_steps=12))


@contextmanager
def no_deprecation():
    """A context in which a DeprecationWarning fails the test."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        yield


# ---------------------------------------------------------------------------- flat = grouped
def test_flat_keywords_give_the_same_model_with_a_warning_naming_the_new_spelling():
    X, y = scene()
    with pytest.warns(DeprecationWarning, match=r"features=FeatureConfig\(hinge_spacing=\.\.\.\)"
                      r".*objective=ObjectiveConfig\(n_steps=\.\.\.\)"):
        flat = AutomorphingHilbertMap(**FLAT_KW, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        grouped = AutomorphingHilbertMap(**GROUPED_KW, random_state=0)
    assert flat.get_params(deep=False) == grouped.get_params(deep=False)
    np.testing.assert_array_equal(flat.fit(X, y).predict_proba(GRID),
                                  grouped.fit(X, y).predict_proba(GRID))
    np.testing.assert_array_equal(flat.hinges_, grouped.hinges_)


def test_a_flat_keyword_beside_its_config_replaces_that_field():
    with pytest.warns(DeprecationWarning):
        m = AutomorphingHilbertMap(**NO_BACKGROUND, n_steps=100)
    assert m.objective == ObjectiveConfig(n_steps=100, tol=0.01)
    assert m.posterior.background is None
    with pytest.raises(TypeError, match="n_stepz"):
        AutomorphingHilbertMap(n_stepz=3)


def test_flat_attributes_read_and_write_through_the_configs_with_a_warning():
    m = AutomorphingHilbertMap(**GROUPED_KW)
    with pytest.warns(DeprecationWarning, match=r"use \.objective\.n_steps"):
        assert m.n_steps == 12
    with pytest.warns(DeprecationWarning, match=r"objective__n_steps"):
        m.n_steps = 7
    assert m.objective.n_steps == 7 and m.objective.tol is None
    with pytest.warns(DeprecationWarning, match=r"set_params\(features__hinge_spacing=\)"):
        m.set_params(hinge_spacing=0.3)
    assert m.features.hinge_spacing == 0.3
    with pytest.raises(AttributeError):
        m.no_such_thing  # noqa: B018


def test_tiled_fits_agree_for_both_spellings():
    X, y = scene(800)
    with pytest.warns(DeprecationWarning):
        est_flat = AutomorphingHilbertMap(**FLAT_KW)
    a = TiledABHM(est_flat, region_size=2.0, border=0.5, random_state=0).fit(X, y)
    with no_deprecation():
        b = TiledABHM(AutomorphingHilbertMap(**GROUPED_KW), region_size=2.0, border=0.5,
                      random_state=0).fit(X, y)
    np.testing.assert_array_equal(a.predict_proba(GRID), b.predict_proba(GRID))


# ---------------------------------------------------------------------------- nested params
def test_nested_get_and_set_params():
    m = AutomorphingHilbertMap()
    p = m.get_params()
    assert p["features__hinge_spacing"] == 1.0 and p["objective__n_steps"] == 50
    assert p["posterior__background"] == "bhm"
    assert set(m.get_params(deep=False)) == {"features", "posterior", "objective", "area",
                                             "device", "dtype", "n_threads", "random_state"}
    with no_deprecation():
        m.set_params(features__hinge_spacing=0.5, objective__n_steps=3, random_state=2)
    assert m.features == FeatureConfig(hinge_spacing=0.5) and m.objective.n_steps == 3
    assert m.random_state == 2
    with pytest.raises(ValidationError, match="features allows"):
        m.set_params(features__n_steps=3)
    # a copy from get_params(deep=False) is the same model (what TiledABHM's tiles do)
    assert AutomorphingHilbertMap(**m.get_params(deep=False)).get_params() == m.get_params()


def test_every_flat_keyword_has_one_config_field():
    names = [f.name for cfg in (FeatureConfig, PosteriorConfig, ObjectiveConfig)
             for f in dataclasses.fields(cfg)]
    assert len(names) == len(set(names)) == len(FLAT) == 22
    assert {FLAT[k] for k in ("hinge_spacing", "cutoff")} == {"features"}
    assert {FLAT[k] for k in ("prior_gamma_rate", "background", "bias")} == {"posterior"}
    assert {FLAT[k] for k in ("n_steps", "refresh_margin")} == {"objective"}


def test_hinges_in_a_config_are_comparable_and_fit_the_same():
    H = np.array([[1.0, 1.5], [2.0, 2.5], [3.0, 1.0]])
    a, b = FeatureConfig(hinges=H), FeatureConfig(hinges=H.tolist())
    assert a == b and hash(a) == hash(b)
    X, y = scene()
    kw = dict(posterior=PosteriorConfig(background=None), objective=ObjectiveConfig(n_steps=5),
              random_state=0)
    m = AutomorphingHilbertMap(features=FeatureConfig(hinges=H, lengthscale=0.4), **kw).fit(X, y)
    np.testing.assert_array_equal(m.initial_hinges_, H)


def test_grouped_and_flat_params():
    p = grouped_params({"hinge_spacing": 2.0, "objective__lr": 0.1, "region_size": 8.0},
                       base=NO_BACKGROUND)
    assert p["features"] == FeatureConfig(hinge_spacing=2.0)
    assert p["objective"] == ObjectiveConfig(n_steps=500, tol=0.01, lr=0.1)
    assert p["posterior"] == PosteriorConfig(background=None) and p["region_size"] == 8.0
    assert flat_params(p) == {"hinge_spacing": 2.0, "background": None, "n_steps": 500,
                              "lr": 0.1, "tol": 0.01, "region_size": 8.0}
    with pytest.raises(ValidationError, match="features__n_steps"):
        grouped_params({"features__n_steps": 3})


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kw, message", [
    (dict(features=FeatureConfig(hinge_spacing=-1)),
     "features.hinge_spacing must be > 0, got -1"),
    (dict(features=FeatureConfig(init="random")), "features.init must be one of"),
    (dict(features=FeatureConfig(hinges=[[0.0, 1.0, 2.0]])), "features.hinges"),
    (dict(features=FeatureConfig(cutoff=0)), "features.cutoff must be > 0"),
    (dict(posterior=PosteriorConfig(prior_gamma_rate=-2.0)),
     "posterior.prior_gamma_rate must be > 0, got -2.0"),
    (dict(posterior=PosteriorConfig(bias="yes")), "posterior.bias must be True, False or a"),
    (dict(posterior=PosteriorConfig(background="fine")), "posterior.background must be None"),
    (dict(posterior=PosteriorConfig(prior_weight_std=float("nan"))),
     "posterior.prior_weight_std must be finite"),
    (dict(objective=ObjectiveConfig(n_steps=0)), "objective.n_steps must be >= 1, got 0"),
    (dict(objective=ObjectiveConfig(tol=-0.1)), "objective.tol must be > 0"),
    (dict(objective={"n_steps": 3}), "objective must be a ObjectiveConfig"),
    (dict(dtype="float16"), "dtype must be one of"),
])
def test_bad_values_are_named_with_their_config_before_any_work(kw, message):
    X, y = scene(100)
    m = AutomorphingHilbertMap(**kw)
    with pytest.raises(ValidationError, match=message.replace("(", r"\(")):
        m.fit(X, y)
    assert not hasattr(m, "extent_")  # nothing was fitted
    with pytest.raises(ValidationError, match=message.replace("(", r"\(")):
        TiledABHM(m).fit(X, y)
    cfg = next((v for v in kw.values() if hasattr(v, "check")), None)
    if cfg is not None:
        with pytest.raises(ValidationError, match=message.replace("(", r"\(")):
            cfg.check()


# ---------------------------------------------------------------------------- files
def _as_written_before(params: dict) -> dict:
    """The parameters of a file as earlier releases wrote them: flat."""
    flat = {k: v for k, v in params.items() if not isinstance(v, dict)}
    for group in ("features", "posterior", "objective"):
        flat.update(params[group])
    return flat


def _rewrite(path, out, edit):
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["__format__"]))
        arrays = {k: z[k] for k in z.files if k != "__format__"}
    edit(header["meta"])
    return save_npz(out, kind=header["kind"], version=header["version"], meta=header["meta"],
                    arrays=arrays)


def test_new_files_record_the_configs_and_round_trip(tmp_path):
    X, y = scene()
    m = AutomorphingHilbertMap(**GROUPED_KW, random_state=0).fit(X, y)
    path = m.save(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as z:
        params = json.loads(str(z["__format__"]))["meta"]["params"]
    assert params["features"]["hinge_spacing"] == 0.7 and "hinges" not in params["features"]
    assert params["objective"]["n_steps"] == 12 and "n_steps" not in params
    with no_deprecation():
        m2 = load(path)
    assert m2.get_params(deep=False) == m.get_params(deep=False)
    np.testing.assert_array_equal(m2.predict_proba(GRID), m.predict_proba(GRID))


def test_files_written_before_the_configs_load_unchanged(tmp_path):
    X, y = scene(800)
    m = AutomorphingHilbertMap(**GROUPED_KW, random_state=0).fit(X, y)
    t = TiledABHM(AutomorphingHilbertMap(**GROUPED_KW), region_size=2.0, border=0.5,
                  random_state=0).fit(X, y)

    def flat_params_of(key):
        def edit(meta):
            meta[key] = _as_written_before(meta[key])
            assert "hinge_spacing" in meta[key] and "features" not in meta[key]
        return edit

    old = _rewrite(m.save(tmp_path / "m.npz"), tmp_path / "old.npz", flat_params_of("params"))
    old_t = _rewrite(t.save(tmp_path / "t.npz"), tmp_path / "old_t.npz",
                     flat_params_of("estimator"))
    with no_deprecation():
        m2, t2 = load(old), load(old_t)
    assert m2.get_params(deep=False) == m.get_params(deep=False)
    assert t2.estimator.get_params(deep=False) == t.estimator.get_params(deep=False)
    np.testing.assert_array_equal(m2.predict_proba(GRID), m.predict_proba(GRID))
    np.testing.assert_array_equal(t2.predict_proba(GRID), t.predict_proba(GRID))


def test_params_from_json_fills_in_what_old_records_lack():
    p = params_from_json({"n_steps": 9, "random_state": 1}, background_default=None)
    assert p["objective"].n_steps == 9 and p["posterior"].background is None
    assert p["random_state"] == 1
    p = params_from_json({"posterior": {"background": "coarse"}})
    assert p["posterior"].background == "coarse"


# ---------------------------------------------------------------------------- routing
def test_evaluate_routes_flat_options_into_the_configs_without_a_warning():
    from potmap.api import evaluate, model_options
    from potmap.sim import simulate

    takes = model_options("abhm")
    assert {"features", "posterior", "objective", "hinge_spacing", "lengthscale",
            "n_steps", "region_size"} <= set(takes)
    seq = simulate("indoor", n_scans=4, seed=0)
    with no_deprecation():
        r = evaluate(seq, "abhm", protocol="beams", seed=0, measure_query=False,
                     params={"hinge_spacing": 2.0, "n_steps": 3, "background": None})
    est = r.estimator.estimator
    assert est.features.hinge_spacing == 2.0 and est.objective.n_steps == 3
    assert est.posterior.background is None
    assert r.params == {"hinge_spacing": 2.0, "n_steps": 3, "background": None}


def test_the_command_line_hinge_spacing_reaches_abhm(tmp_path):
    from potmap.cli import app

    runner = CliRunner()
    scans = tmp_path / "s.npz"
    assert runner.invoke(app, ["simulate", "--world", "indoor", "--scans", "3", "--seed", "0",
                               "--out", str(scans)]).exit_code == 0
    out = tmp_path / "a.npz"
    with no_deprecation():
        r = runner.invoke(app, ["fit", str(scans), "--model", "abhm", "--hinge-spacing", "2.5",
                                "--lengthscale", "0.9", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "Deprecat" not in r.output
    est = load(out).estimator
    assert est.features.hinge_spacing == 2.5 and est.features.lengthscale == 0.9
