"""Bayesian Hilbert Maps: VI against direct computations, sequential fitting, files, bad input."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from potmap.errors import FileFormatError, NotFittedError, ValidationError
from potmap.evaluation import compute_metrics
from potmap.features import HingeGrid
from potmap.models import BayesianHilbertMap, jj_lambda

SPACING = 0.5


def wall_data(n=600, seed=0, x0=0.0):
    """Points in a 4 x 4 m box, occupied right of a wall at x = 2 + x0 (with label noise)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 4, (n, 2)) + [x0, 0]
    y = (X[:, 0] > 2 + x0).astype(int)
    flip = rng.random(n) < 0.05
    y[flip] = 1 - y[flip]
    return X, y


def dense_design(model, X):
    """Every lattice's features (fine, then coarse), then the bias column."""
    F = np.hstack([g.features(X).toarray() for g in model.grids_])
    if model.bias:
        F = np.hstack([F, np.ones((X.shape[0], 1))])
    return F


def reference_em(F, y, m0, P0, n_iter=300, diag=False):
    """Textbook JJ variational EM with a fixed Gaussian prior N(m0, P0^-1), dense numpy."""
    b = P0 @ m0 + F.T @ (y - 0.5)
    S0 = np.linalg.inv(P0)
    xi = np.sqrt((F @ m0) ** 2 + np.einsum("ij,jk,ik->i", F, S0, F))
    for _ in range(n_iter):
        lam = np.tanh(xi / 2) / (4 * xi)
        P = P0 + 2 * (F.T * lam) @ F
        m = np.linalg.solve(P, b)
        if diag:
            S = np.diag(1.0 / np.diag(P))
        else:
            S = np.linalg.inv(P)
        xi = np.sqrt((F @ m) ** 2 + np.einsum("ij,jk,ik->i", F, S, F))
    return m, P, S


def test_lambda_safe_at_zero():
    xi = np.array([0.0, 1e-12, 1e-5, 1e-3, 1.0, 50.0, -2.0])
    lam = jj_lambda(xi)
    assert np.isfinite(lam).all()
    assert lam[0] == pytest.approx(0.125)
    ref = np.tanh(np.abs(xi[3:]) / 2) / (4 * np.abs(xi[3:]))
    np.testing.assert_allclose(lam[3:], ref, rtol=1e-12)
    np.testing.assert_allclose(lam[2], 0.125 - 1e-10 / 96, rtol=1e-12)


@pytest.mark.parametrize("bias", [False, True])
def test_full_covariance_equals_direct_computation(bias):
    X, y = wall_data(300)
    model = BayesianHilbertMap(hinge_spacing=1.0, covariance="full", bias=bias, n_iter=300,
                               tol=1e-10, prior_var=10.0, coarse_spacing=None).fit(X, y)
    F = dense_design(model, X)
    M = F.shape[1]
    m, P, S = reference_em(F, y, np.zeros(M), np.eye(M) / 10.0, n_iter=150)
    np.testing.assert_allclose(model.mean_, m, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(model.var_, np.diag(S), rtol=1e-6)
    # predictive follows the probit formula with the full covariance
    Xq = np.array([[0.5, 0.5], [3.5, 1.0]])
    Fq = dense_design(model, Xq)
    mu, var = model.predict_logit(Xq)
    np.testing.assert_allclose(mu, Fq @ m, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(var, np.einsum("ij,jk,ik->i", Fq, S, Fq), rtol=1e-6)


@pytest.mark.parametrize("bias", [False, True])
def test_mean_field_fixed_point(bias):
    X, y = wall_data(400, seed=1)
    model = BayesianHilbertMap(hinge_spacing=0.8, bias=bias, n_iter=300, tol=1e-10,
                               prior_var=10.0).fit(X, y)
    F = dense_design(model, X)
    M = F.shape[1]
    assert M > model.grid_.n_hinges + bias  # the default coarse lattice is in the model
    m, P, S = reference_em(F, y, np.zeros(M), np.eye(M) / 10.0, n_iter=150, diag=True)
    # the exact mean P^-1 b -- not the authors' b / diag(P)
    np.testing.assert_allclose(model.mean_, m, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(model.var_, 1.0 / np.diag(P), rtol=1e-5)
    # mean-field stationarity: m_d = (b_d - sum_{e != d} P_de m_e) / P_dd
    b = F.T @ (y - 0.5)
    off = P - np.diag(np.diag(P))
    np.testing.assert_allclose(model.mean_, (b - off @ model.mean_) / np.diag(P), atol=1e-4)
    jacobi = b / np.diag(P)
    assert np.abs(jacobi - model.mean_).max() > 0.1  # the two really differ


@pytest.mark.parametrize("covariance", ["diag", "full"])
def test_sequential_equals_fit_with_first_posterior_as_prior(covariance):
    Xa, ya = wall_data(300, seed=2)
    Xb, yb = wall_data(300, seed=3)
    kw = dict(hinge_spacing=1.0, covariance=covariance, scan_n_iter=150, tol=1e-10,
              area=(-2, -2, 6, 6), coarse_spacing=None, bias=False, precision_discount=1.0)
    model = BayesianHilbertMap(**kw).partial_fit(Xa, ya)
    m_a = model.mean_.copy()
    if covariance == "full":
        P_a = model._full_prec.copy()
    else:
        P_a = np.diag(1.0 / model.var_)
    model.partial_fit(Xb, yb)
    F = dense_design(model, Xb)
    m, P, S = reference_em(F, yb, m_a, P_a, n_iter=150, diag=covariance == "diag")
    assert model.mean_.shape == (81,)  # the given area was enough: no growth
    np.testing.assert_allclose(model.mean_, m, rtol=1e-4, atol=1e-4)
    expected_var = np.diag(S) if covariance == "full" else 1.0 / np.diag(P)
    np.testing.assert_allclose(model.var_, expected_var, rtol=1e-4)
    assert model.n_scans_ == 2


@pytest.mark.parametrize("discount", [1.0, 2.0])
def test_sequential_multiscale_with_discount(discount):
    """Fine + coarse lattice + bias: the mean is the JJ mean under the previous posterior; the
    precision a scan adds is divided by ``precision_discount``."""
    Xa, ya = wall_data(300, seed=2)
    Xb, yb = wall_data(300, seed=3)
    model = BayesianHilbertMap(hinge_spacing=1.0, coarse_spacing=3.0, scan_n_iter=40,
                               tol=1e-10, area=(-2, -2, 6, 6), precision_discount=discount)
    model.partial_fit(Xa, ya)
    m_a, p_a = model.mean_.copy(), 1.0 / model.var_
    model.partial_fit(Xb, yb)
    F = dense_design(model, Xb)
    assert F.shape[1] == model.n_weights_ > model.grid_.n_hinges + 1
    m, P, _ = reference_em(F, yb, m_a, np.diag(p_a), n_iter=150, diag=True)
    np.testing.assert_allclose(model.mean_, m, rtol=1e-3, atol=1e-3)  # partial_fit's CG tol
    np.testing.assert_allclose(1.0 / model.var_, p_a + (np.diag(P) - p_a) / discount,
                               rtol=1e-4)


def test_sequential_counts_each_scan_once():
    """Re-fitting the same scan's data many EM iterations must not keep adding precision."""
    X, y = wall_data(300)
    for kw, low in (({"coarse_spacing": None, "bias": False}, 0.5), ({}, 0.2)):
        few = BayesianHilbertMap(hinge_spacing=SPACING, scan_n_iter=1, **kw).partial_fit(X, y)
        many = BayesianHilbertMap(hinge_spacing=SPACING, scan_n_iter=50, **kw).partial_fit(X, y)
        ratio = many.var_ / few.var_  # counting the data 50 times would give about 1/50
        assert low < ratio.min() and ratio.max() < 2.0


def test_wall_map_accuracy_and_std():
    X, y = wall_data(2000)
    Xt, yt = wall_data(1000, seed=9)
    for kw in ({}, {"coarse_spacing": None, "bias": False}):
        model = BayesianHilbertMap(hinge_spacing=SPACING, area=(-5, -5, 10, 10), **kw).fit(X, y)
        m = compute_metrics(yt, model.predict_proba(Xt)[:, 1])
        assert m.auc > 0.9 and m.acc > 0.9
        p, sd = model.predict_std(np.array([[1.0, 2.0], [8.0, 8.0], [100.0, 100.0]]))
        assert sd[1] > sd[0] > 0  # unseen space is more uncertain than the fitted map
        if kw:  # a single lattice without bias knows nothing of unseen space
            assert p[1] == pytest.approx(0.5) and p[2] == pytest.approx(0.5)
        else:  # the bias carries the background occupancy (here about half the data)
            assert abs(p[2] - y.mean()) < 0.2


def test_grows_area_for_later_scans():
    Xa, ya = wall_data(300)
    Xb, yb = wall_data(300, x0=20.0)
    model = BayesianHilbertMap(hinge_spacing=SPACING, bias=False).partial_fit(Xa, ya)
    before = model.predict_proba(Xa)[:, 1]
    shapes = [g.shape for g in model.grids_]
    model.partial_fit(Xb, yb)
    assert all(g.shape[0] > s[0] for g, s in zip(model.grids_, shapes, strict=True))  # both lattices grew
    after_a = model.predict_proba(Xa)[:, 1]
    np.testing.assert_allclose(before, after_a, atol=1e-9)  # old region untouched by the move
    pb = model.predict_proba(Xb)[:, 1]
    assert compute_metrics(yb, pb).auc > 0.9


def test_save_load_roundtrip(tmp_path):
    X, y = wall_data(500)
    for cov in ("diag", "full"):
        model = BayesianHilbertMap(hinge_spacing=1.0, covariance=cov, bias=True).fit(X, y)
        path = model.save(tmp_path / f"m_{cov}.npz")
        loaded = BayesianHilbertMap.load(path)
        Xq = np.random.default_rng(0).uniform(-1, 5, (200, 2))
        np.testing.assert_array_equal(model.predict_proba(Xq), loaded.predict_proba(Xq))
        assert loaded.get_params() == model.get_params()


def test_kernel_map_export_matches():
    X, y = wall_data(500)
    model = BayesianHilbertMap(hinge_spacing=SPACING).fit(X, y)
    km = model.to_kernel_map()
    Xq = np.random.default_rng(0).uniform(0, 4, (300, 2))
    np.testing.assert_allclose(km.predict_proba(Xq), model.predict_proba(Xq), atol=1e-9)


def test_load_errors(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file at all")
    with pytest.raises(FileFormatError, match="corrupt"):
        BayesianHilbertMap.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(FileFormatError, match="not a potmap"):
        BayesianHilbertMap.load(other)
    X, y = wall_data(100)
    path = BayesianHilbertMap(hinge_spacing=1.0).fit(X, y).save(tmp_path / "m.npz")
    import json
    import zipfile

    with zipfile.ZipFile(path) as z:
        with z.open("__format__.npy") as fh:
            head = np.lib.format.read_array(fh)
    hdr = json.loads(str(head[()]))
    hdr["version"] = 99
    d = dict(np.load(path))
    d["__format__"] = np.array(json.dumps(hdr))
    np.savez(tmp_path / "v99.npz", **d)
    with pytest.raises(FileFormatError, match="version 99"):
        BayesianHilbertMap.load(tmp_path / "v99.npz")


def test_not_fitted():
    with pytest.raises(NotFittedError):
        BayesianHilbertMap().predict_proba([[0, 0]])


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"hinge_spacing": -1}, "hinge_spacing"), ({"gamma": 0}, "gamma"),
     ({"lengthscale": -2}, "lengthscale"), ({"prior_var": 0}, "prior_var"),
     ({"covariance": "banded"}, "covariance"), ({"n_iter": 0}, "n_iter"),
     ({"gamma": 1.0, "lengthscale": 1.0}, "either")],
)
def test_bad_parameters(kw, match):
    X, y = wall_data(50)
    with pytest.raises(ValidationError, match=match):
        BayesianHilbertMap(**kw).fit(X, y)


def test_bad_data():
    X, y = wall_data(50)
    m = BayesianHilbertMap()
    with pytest.raises(ValidationError, match="only 0"):
        m.fit(X, y * 2)
    Xn = X.copy()
    Xn[3, 1] = np.nan
    with pytest.raises(ValidationError, match="non-finite"):
        m.fit(Xn, y)
    with pytest.raises(ValidationError, match="shape"):
        m.fit(X[:, :1], y)
    with pytest.raises(ValidationError, match="empty"):
        m.fit(np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(ValidationError, match="covariance='full' allows"):
        BayesianHilbertMap(covariance="full", hinge_spacing=0.01).fit(X, y)


def test_empty_and_all_free_scans():
    X, y = wall_data(300)
    m = BayesianHilbertMap(hinge_spacing=SPACING).partial_fit(X, y)
    before = m.mean_.copy()
    m.partial_fit(np.zeros((0, 2)), np.zeros(0))
    np.testing.assert_array_equal(m.mean_, before)
    free = np.random.default_rng(0).uniform(0, 1.5, (200, 2))
    m.partial_fit(free, np.zeros(200))
    assert m.predict_proba([[0.75, 0.75]])[0, 1] < 0.2
    assert np.isfinite(m.mean_).all()


@settings(max_examples=25, deadline=None)
@given(
    gamma=st.floats(1e-2, 1e4),
    px=st.floats(-1e5, 1e5),
    py=st.floats(-1e5, 1e5),
    bias=st.booleans(),
)
def test_probabilities_bounded_and_finite(gamma, px, py, bias):
    X, y = wall_data(120)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = BayesianHilbertMap(hinge_spacing=1.0, gamma=gamma, bias=bias, n_iter=5).fit(X, y)
    P = model.predict_proba(np.array([[px, py], [1.0, 1.0]]))
    assert np.isfinite(P).all() and (P >= 0).all() and (P <= 1).all()
    np.testing.assert_allclose(P.sum(1), 1.0)
    assert np.isfinite(model.mean_).all() and np.isfinite(model.var_).all()


def test_far_points_float_underflow_no_nan():
    """Points so far from every hinge that all features underflow (the authors' NaN case)."""
    X, y = wall_data(100)
    Xfar = np.vstack([X, [[1e4, 1e4]]])
    yfar = np.append(y, 1)
    model = BayesianHilbertMap(hinge_spacing=1.0, area=(0, 0, 4, 4), bias=False,
                               n_iter=5).fit(Xfar, yfar)
    assert np.isfinite(model.mean_).all()


def test_lengthscale_much_larger_than_spacing_is_refused():
    X, y = wall_data(50)
    with pytest.raises(ValidationError, match="dense"):
        BayesianHilbertMap(hinge_spacing=0.1, lengthscale=5.0).fit(X, y)


def test_grid_shape_matches_area():
    g = HingeGrid.from_area((0, 0, 4, 2), 0.5, 2.0)
    assert g.shape == (9, 5)


def test_loads_version_1_file_as_single_lattice(tmp_path):
    """A file written before the coarse lattice existed reads back as the model it was."""
    from potmap.io.atomic import save_npz

    X, y = wall_data(300)
    old = BayesianHilbertMap(hinge_spacing=SPACING, bias=True, coarse_spacing=None,
                             precision_discount=1.0, prior_var=10.0).fit(X, y)
    params = {k: v for k, v in old.get_params().items()
              if k not in ("random_state", "coarse_spacing", "coarse_lengthscale",
                           "coarse_prior_var", "precision_discount", "bias_reach")}
    g = old.grid_
    meta = {"params": params, "n_scans": 0,
            "grid": {"origin": list(map(float, g.origin)), "spacing": g.spacing,
                     "shape": list(map(int, g.shape)), "gamma": g.gamma, "cutoff": g.cutoff}}
    path = save_npz(tmp_path / "v1.npz", kind="bhm", version=1, meta=meta,
                    arrays={"mean": old.mean_, "prec": 1.0 / old.var_})
    loaded = BayesianHilbertMap.load(path)
    assert loaded.coarse_spacing is None and len(loaded.grids_) == 1
    # it was fitted and predicted with its bias everywhere, and reads back so
    assert loaded.extent_ is None
    old.set_params(bias_reach=np.inf)
    Xq = np.random.default_rng(1).uniform(-1, 5, (100, 2))
    np.testing.assert_array_equal(loaded.predict_proba(Xq), old.predict_proba(Xq))


@pytest.mark.parametrize(("kw", "match"), [
    ({"coarse_spacing": 0.1}, "coarse_spacing"), ({"coarse_spacing": "big"}, "coarse_spacing"),
    ({"precision_discount": 0.5}, "precision_discount"),
    ({"coarse_spacing": None, "coarse_lengthscale": 1.0}, "needs coarse_spacing"),
    ({"coarse_lengthscale": -1.0}, "coarse_lengthscale"),
])
def test_bad_multiscale_parameters(kw, match):
    X, y = wall_data(50)
    with pytest.raises(ValidationError, match=match):
        BayesianHilbertMap(hinge_spacing=0.5, **kw).fit(X, y)


@pytest.mark.parametrize("protocol", ["beams", "sparse"])
def test_defaults_beat_the_floor_and_the_single_lattice(protocol):
    """On a simulated building (a dev seed), the default BHM (coarse lattice, bias, discount)
    beats the kNN floor in AUC and NLL, and the single-lattice model's NLL by a margin."""
    from potmap.evaluation.runner import evaluate
    from potmap.models.bhm import SINGLE_SCALE
    from potmap.sim import simulate

    seq = simulate("indoor", n_scans=60, seed=1)
    kw = dict(protocol=protocol, seed=0, measure_query=False)
    floor = evaluate(seq, "knn", **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bhm = evaluate(seq, "bhm", **kw)
        single = evaluate(seq, "bhm", params=SINGLE_SCALE, **kw)
    assert bhm.auc >= floor.auc and bhm.nll <= floor.nll
    assert bhm.nll < 0.8 * single.nll


def test_fit_scans_reports_each_scan_to_its_callback():
    from potmap.sim import simulate

    scans = simulate("indoor", n_scans=4, seed=3)
    seen = []
    m = BayesianHilbertMap(area=scans.bounds()).fit_scans(
        iter(scans), callback=lambda i, s: seen.append((i, s)), random_state=0)
    assert [i for i, _ in seen] == [0, 1, 2, 3] and seen[2][1] is scans[2]
    assert m.n_scans_ == 4
