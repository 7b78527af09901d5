"""ABHM over a BHM background: bad values, the joined map, files old and new, and
accuracy against the kNN floor and BHM on a simulated dev seed."""

import json
import warnings

import numpy as np
import pytest

from conftest import abhm
from potmap.errors import ValidationError
from potmap.io.atomic import save_npz
from potmap.models.abhm import AutomorphingHilbertMap, TiledABHM, load
from potmap.models.abhm.background import fit_background

pytestmark = pytest.mark.filterwarnings("ignore::potmap.errors.ConvergenceWarning")


def wall_scene(n=800, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 4, (n, 2))
    y = (np.abs(X[:, 0] - 2.0) < 0.15).astype(int)
    return X, y


@pytest.mark.parametrize("value", ["BHM", "fine", 1, True])
def test_bad_background_names_the_parameter_value_and_choices(value):
    X, y = wall_scene(100)
    with pytest.raises(ValidationError, match=r"background must be None or one of \('bhm', "
                                              r"'coarse'\), got " + repr(value).replace("'", ".")):
        abhm(background=value, n_steps=2, random_state=0).fit(X, y)
    with pytest.raises(ValidationError, match="background"):
        TiledABHM(abhm(background=value)).fit(X, y)


def _flat_v1(params: dict) -> dict:
    """Recorded parameters as version-1 files hold them: flat, without ``background``."""
    flat = {k: v for k, v in params.items() if not isinstance(v, dict)}
    for group in ("features", "posterior", "objective"):
        flat.update(params[group])
    del flat["background"]
    return flat


@pytest.mark.parametrize("kind", ["bhm", "coarse"])
def test_the_map_is_the_background_plus_the_kernels(kind):
    X, y = wall_scene()
    m = abhm(background=kind, n_steps=10, tol=None, random_state=0).fit(X, y)
    bg = fit_background(X, y.astype(float), kind, m.features.cutoff)
    km = m.to_kernel_map()
    nb = m.n_background_kernels_
    assert nb == len(bg) > 0 and m.n_kernels_ == len(km) == nb + m.hinges_.shape[0]
    np.testing.assert_array_equal(km.hinges[:nb], bg.hinges)
    assert km.bias_mean == pytest.approx(bg.bias_mean + m.bias_mean_)
    Xq = np.random.default_rng(1).uniform(0, 4, (40, 2))
    mean, var = km.predict_logit(Xq)
    bm, bv = bg.predict_logit(Xq)
    own = m._own_kernel_map().predict_logit(Xq)
    np.testing.assert_allclose(mean, bm + own[0], atol=1e-9)
    np.testing.assert_allclose(var, bv + own[1], atol=1e-9)
    # the background's geometry is fixed: MC prediction does not move its kernels
    assert not km.extra["hinge_scale"][:nb].any() and not km.extra["log_gamma_scale"][:nb].any()
    # the warm start already corrects the background (a few steps, not from zero)
    assert abs(m.bias_mean_) < 1.0


def test_files_with_a_background_round_trip_and_version_1_files_still_load(tmp_path):
    X, y = wall_scene()
    Xq = np.random.default_rng(2).uniform(0, 4, (50, 2))
    m = abhm(background="bhm", n_steps=10, tol=None, random_state=0).fit(X, y)
    m2 = load(m.save(tmp_path / "abhm.npz"))
    assert m2.posterior.background == "bhm" and m2.n_background_kernels_ == m.n_background_kernels_
    np.testing.assert_array_equal(m2.predict_proba(Xq), m.predict_proba(Xq))
    np.testing.assert_array_equal(m2.predict_std(Xq, method="mc", n_samples=3)[1],
                                  m.predict_std(Xq, method="mc", n_samples=3)[1])

    t = TiledABHM(abhm(background="bhm", n_steps=10, tol=None),
                  region_size=2.0, border=1.0, random_state=0).fit(X, y)
    assert (t.kernel_map_.extra["tile"] == -1).sum() > 0
    t2 = load(t.save(tmp_path / "tiled.npz"))
    assert t2.estimator.posterior.background == "bhm"
    np.testing.assert_array_equal(t2.predict_proba(Xq), t.predict_proba(Xq))

    # a version-1 file (written before the background existed: no such parameter or arrays)
    old = abhm(background=None, n_steps=10, tol=None, random_state=0).fit(X, y)
    path = old.save(tmp_path / "new.npz")
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["__format__"]))
        arrays = {k: z[k] for k in z.files if k != "__format__"}
    header["meta"]["params"] = _flat_v1(header["meta"]["params"])
    v1 = save_npz(tmp_path / "v1.npz", kind="abhm", version=1, meta=header["meta"],
                  arrays=arrays)
    m1 = load(v1)
    assert m1.posterior.background is None and m1.n_background_kernels_ == 0
    np.testing.assert_array_equal(m1.predict_proba(Xq), old.predict_proba(Xq))
    # and a version-1 tiled file, whose estimator parameters lack it
    t_old = TiledABHM(abhm(background=None, n_steps=10, tol=None),
                      region_size=2.0, border=1.0, random_state=0).fit(X, y)
    tp = t_old.save(tmp_path / "tiled_old.npz")
    with np.load(tp, allow_pickle=False) as z:
        header = json.loads(str(z["__format__"]))
        arrays = {k: z[k] for k in z.files if k != "__format__"}
    header["meta"]["estimator"] = _flat_v1(header["meta"]["estimator"])
    tp1 = save_npz(tmp_path / "tiled_v1.npz", kind="abhm-tiled", version=1,
                   meta=header["meta"], arrays=arrays)
    assert load(tp1).estimator.posterior.background is None
    np.testing.assert_array_equal(load(tp1).predict_proba(Xq), t_old.predict_proba(Xq))


@pytest.mark.parametrize("protocol", ["blocks"])
def test_defaults_beat_the_floor_and_bhm_on_a_dev_seed(protocol):
    """On a simulated building (dev seed 1), ABHM with its defaults (the BHM background, 50
    steps) beats the kNN floor and BHM in AUC and NLL (about 12 s on one free core)."""
    from potmap.evaluation.runner import evaluate
    from potmap.sim import simulate

    seq = simulate("indoor", n_scans=15, seed=1)
    kw = dict(protocol=protocol, seed=0, measure_query=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        floor = evaluate(seq, "knn", **kw)
        bhm = evaluate(seq, "bhm", **kw)
        abhm = evaluate(seq, "abhm", **kw)
    assert abhm.auc >= floor.auc and abhm.nll <= floor.nll
    assert abhm.auc >= bhm.auc and abhm.nll <= bhm.nll


def two_rooms(seed=0):
    """Data in x < 1 and x > 3 only: the lattice over their bounding box has untouched hinges
    in 1 < x < 3."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 4, (1200, 2))
    X = X[(X[:, 0] < 1) | (X[:, 0] > 3)]
    y = ((np.abs(X[:, 0] - 0.5) < 0.1) | (np.abs(X[:, 0] - 3.5) < 0.1)).astype(int)
    return X, y


def test_bhm_kernel_map_with_untouched_hinges_predicts_the_bhms_variance():
    from potmap.models.bhm import BayesianHilbertMap

    X, y = two_rooms()
    b = BayesianHilbertMap(area=(0, 0, 4, 4)).fit(X, y)
    Xq = np.column_stack([np.linspace(0, 4, 41), np.full(41, 2.0)])
    mean, var = b.predict_logit(Xq)
    km, full = b.to_kernel_map(), b.to_kernel_map(untouched=True)
    assert len(full) == b.n_weights_ - 1 > len(km)
    for k in (km, full):
        np.testing.assert_allclose(k.predict_logit(Xq)[0], mean, atol=1e-9)
    np.testing.assert_allclose(full.predict_logit(Xq)[1], var, rtol=1e-9)
    gap = np.abs(Xq[:, 0] - 2.0) < 0.5  # between the rooms: only untouched hinges there
    assert (km.predict_logit(Xq)[1][gap] < 0.1 * var[gap]).all()


def test_the_background_is_as_uncertain_as_its_bhm_away_from_the_data():
    from potmap.models.bhm import BayesianHilbertMap

    X, y = two_rooms()
    bg = fit_background(X, y.astype(float), "bhm", 3.5)
    b = BayesianHilbertMap()  # its own lattice: the first chunk's box, padded, then grown
    for s in range(0, X.shape[0], 1000):
        b.partial_fit(X[s:s + 1000], y[s:s + 1000])
    Xq = np.column_stack([np.linspace(0.2, 3.8, 37), np.full(37, 2.0)])
    for got, want in zip(bg.predict_logit(Xq), b.predict_logit(Xq), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert bg.predict_logit([[2.0, 2.0]])[1][0] > 5.0  # the prior variance, not the bias's


def test_groups_give_one_background_update_per_scan():
    from potmap.models.abhm.background import chunks
    from potmap.models.bhm import BayesianHilbertMap

    X, y = two_rooms()
    scan = np.repeat(np.arange(4), -(-X.shape[0] // 4))[:X.shape[0]]
    assert [s.stop - s.start for s in chunks(X.shape[0], scan)] == \
        np.bincount(scan).tolist()
    bg = fit_background(X, y.astype(float), "bhm", 3.5, groups=scan)
    b = BayesianHilbertMap()  # as the runner maps the same points: one scan per partial_fit
    for k in range(4):
        b.partial_fit(X[scan == k], y[scan == k])
    Xq = np.random.default_rng(3).uniform(-1, 5, (30, 2))
    for got, want in zip(bg.predict_logit(Xq), b.predict_logit(Xq), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert not np.allclose(bg.predict_logit(Xq)[0],
                           fit_background(X, y.astype(float), "bhm", 3.5).predict_logit(Xq)[0])
    t = TiledABHM(abhm(n_steps=3), region_size=8.0, random_state=0)
    np.testing.assert_array_equal(t.fit(X, y, groups=scan).kernel_map_.weight_mean[:len(bg)],
                                  bg.weight_mean)
    with pytest.raises(ValidationError, match=rf"groups must have shape \({X.shape[0]},\)"):
        abhm(n_steps=2).fit(X, y, groups=scan[:-1])


def test_over_a_background_the_weight_prior_is_tighter_and_tiles_learn_no_bias():
    from potmap.models.abhm import NO_BACKGROUND

    assert AutomorphingHilbertMap()._validated()["weight_std"] == 3.0
    assert abhm(**NO_BACKGROUND)._validated()["weight_std"] == 10.0
    assert abhm(prior_weight_std=7.0)._validated()["weight_std"] == 7.0
    X, y = two_rooms()
    bg = fit_background(X, y.astype(float), "bhm", 3.5)
    t = TiledABHM(abhm(n_steps=5), region_size=2.0, border=1.0,
                  random_state=0).fit(X, y)
    assert t.bias_ == bg.bias_mean and t.bias_var_ == bg.bias_var
    assert t.kernel_map_.bias_mean == bg.bias_mean
    old = TiledABHM(abhm(background=None, n_steps=5), region_size=2.0,
                    border=1.0, random_state=0).fit(X, y)
    assert old.bias_ != 0.0 and old.bias_var_ > 0.0  # without one, the shared bias is learned
