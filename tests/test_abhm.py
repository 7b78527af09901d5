"""Automorphing BHM: gradients, ELBO, recovery of a known kernel, tiles, files, bad input."""

import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from conftest import abhm, digests_under_hash_seeds
from potmap.data import Scan, ScanSequence
from potmap.errors import ConvergenceWarning, FileFormatError, NotFittedError, ValidationError
from potmap.features import rbf_features
from potmap.models import BayesianHilbertMap, KernelMap
from potmap.models.abhm import (
    ABHMPrior,
    AutomorphingHilbertMap,
    BernoulliLogitLikelihood,
    NeighbourList,
    ObjectiveConfig,
    TiledABHM,
    VariationalELBO,
    VariationalPosterior,
    fit_abhm_scans,
    initial_hinges,
    load,
)
from potmap.models.abhm.features import dense_logit_moments, sparse_logit_moments

# short fits on purpose: their ConvergenceWarnings are expected (one test checks the warning)
pytestmark = pytest.mark.filterwarnings("ignore::potmap.errors.ConvergenceWarning")

# the automorphing kernels alone: these tests check their mechanics on toy scenes, without the
# BHM background of the defaults (tests/test_abhm_background.py covers it)
FAST = dict(random_state=0, background=None)


def wall_scene(n=1500, seed=0, size=(4.0, 4.0), wall_x=2.0, thickness=0.15):
    """Points in a box, occupied on a wall ``|x - wall_x| < thickness`` (5% label noise)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 1, (n, 2)) * np.asarray(size)
    y = (np.abs(X[:, 0] - wall_x) < thickness).astype(int)
    flip = rng.random(n) < 0.05
    y[flip] = 1 - y[flip]
    return X, y


def small_problem(seed=0):
    X, y = wall_scene(300, seed=seed)
    H = initial_hinges((0, 0, 4, 4), spacing=1.0, random_state=0)
    q = VariationalPosterior(H, np.full(len(H), 2.0), bias="learn")
    prior = ABHMPrior(H, 1.0, 1.05, 0.1, 3.0, 3.0)
    nl = NeighbourList(X, cutoff=3.5, margin=0.2)
    nl.build(H, np.full(len(H), 0.5))
    return X, y, q, prior, nl


# ---------------------------------------------------------------------------- pieces
def test_gradients_reach_every_variational_parameter():
    X, y, q, prior, nl = small_problem()
    elbo = VariationalELBO(BernoulliLogitLikelihood(), q, prior, len(X), 3.5)
    r, c = (torch.as_tensor(a) for a in nl.batch(None))
    g = torch.Generator().manual_seed(0)
    terms = elbo(torch.as_tensor(X, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32),
                 r, c, n_samples=2, generator=g)
    (-terms.elbo).backward()
    names = dict(q.named_parameters())
    assert set(names) == {"hinge_loc", "raw_hinge_scale", "log_gamma_loc", "raw_log_gamma_scale",
                          "weight_loc", "raw_weight_scale", "bias_loc", "raw_bias_scale"}
    for name, t in names.items():
        assert t.grad is not None, name
        assert torch.isfinite(t.grad).all(), name
        assert float(t.grad.abs().max()) > 0, f"no gradient reaches {name}"
    assert terms.elbo.dtype == torch.float64


def test_sparse_moments_match_dense_and_numpy_features():
    X, y, q, prior, nl = small_problem()
    with torch.no_grad():
        q.weight_loc.copy_(torch.randn(q.n_kernels, generator=torch.Generator().manual_seed(1)))
    H, G = q.sample_geometry(3, torch.Generator().manual_seed(0))
    Xt = torch.as_tensor(X, dtype=torch.float64)
    H, G = H.detach().double(), G.detach().double()
    wm, wv = q.weight_loc.detach().double(), q.weight_var.detach().double()
    r, c = (torch.as_tensor(a) for a in nl.batch(None))
    m_s, v_s = sparse_logit_moments(Xt[r], r, c, H, G, wm, wv, 3.5, len(X))
    # against the truncated numpy features of potmap.features, sample by sample
    for s in range(3):
        F = rbf_features(X, H[s].numpy(), G[s].numpy(), cutoff=3.5)
        np.testing.assert_allclose(m_s[s].numpy(), F @ wm.numpy(), rtol=1e-10, atol=1e-12)
        F.data **= 2
        np.testing.assert_allclose(v_s[s].numpy(), F @ wv.numpy(), rtol=1e-10, atol=1e-12)
    # the dense reference differs only by the truncated tails (phi < 2.2e-3 each)
    m_d, _ = dense_logit_moments(Xt, H, G, wm, wv)
    assert float((m_s - m_d).abs().max()) < 0.05 * float(wm.abs().max())


def test_neighbour_list_covers_every_pair_and_refreshes():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 5, (400, 2))
    H = rng.uniform(0, 5, (30, 2))
    ls = rng.uniform(0.2, 0.6, 30)
    nl = NeighbourList(X, cutoff=3.5, margin=0.1)
    nl.build(H, ls)
    d = np.sqrt(((X[:, None] - H[None]) ** 2).sum(-1))
    inside = set(zip(*np.nonzero(d <= 3.5 * ls[None]), strict=True))
    assert inside <= set(zip(nl.rows.tolist(), nl.cols.tolist(), strict=True))
    assert np.all(np.diff(nl.rows) >= 0)
    # a minibatch gets exactly its points' pairs
    idx = np.array([5, 17, 3])
    local, cols = nl.batch(idx)
    for i, p in enumerate(idx):
        np.testing.assert_array_equal(np.sort(cols[local == i]), np.sort(nl.cols[nl.rows == p]))
    assert not nl.needs_refresh(H + 0.05, ls)
    # drifted past margin + slack * cutoff * lengthscale
    assert nl.needs_refresh(H + [0.1 + 0.25 * 3.5 * ls.max() + 0.01, 0.0], ls)
    assert nl.needs_refresh(H, ls * 1.6)               # widened past slack and margin


def test_positive_constraint_round_trip_and_kl_is_zero_at_the_prior():
    q = VariationalPosterior(np.zeros((2, 2)), np.ones(2), hinge_scale=0.7, weight_scale=3.0)
    np.testing.assert_allclose(q.hinge_scale.detach().numpy(), 0.7, rtol=1e-6)
    prior = ABHMPrior(np.zeros((2, 2)), 0.7, 1.05, 1.0, 3.0, 3.0)
    with torch.no_grad():
        q.bias_loc.zero_()
        q.raw_bias_scale.copy_(q.raw_weight_scale[0])
    kl = q.kl_divergence(prior).detach()
    # h and w terms vanish; the LogNormal/Gamma term is positive
    assert float(kl) > 0
    from potmap.models.abhm.posterior import _kl_lognormal_gamma
    rest = float(kl) - float(_kl_lognormal_gamma(q.log_gamma_loc.detach().double(),
                                                 q.log_gamma_scale.detach().double(), 1.05, 1.0))
    assert abs(rest) < 1e-4
    # closed-form LogNormal/Gamma KL against a Monte Carlo estimate
    mu, sig = torch.tensor([0.3], dtype=torch.float64), torch.tensor([0.4], dtype=torch.float64)
    lq = torch.distributions.LogNormal(mu, sig)
    z = lq.sample((200_000,), ).squeeze(-1)
    mc = (lq.log_prob(z.unsqueeze(-1)).squeeze(-1)
          - torch.distributions.Gamma(2.0, 3.0).log_prob(z)).mean()
    assert float(_kl_lognormal_gamma(mu, sig, 2.0, 3.0)) == pytest.approx(float(mc), abs=0.01)


# ---------------------------------------------------------------------------- fitting
def test_elbo_increases_on_a_tiny_problem():
    X, y = wall_scene(400)
    m = abhm(init="halton", init_weights="zero", n_steps=150, tol=None,
                               **FAST).fit(X, y)
    h = m.elbo_history_
    assert h.shape == (150,) and m.n_iter_ == 150
    assert h[-20:].mean() > h[:20].mean() + 0.2 * abs(h[:20].mean())
    assert np.isfinite(h).all()


def test_recovers_known_location_and_width():
    """Data drawn from one kernel (a round pillar): the fit finds its centre and width."""
    rng = np.random.default_rng(3)
    h_true, ls_true, w_true, b_true = np.array([1.0, 2.0]), 0.5, 8.0, -4.0
    X = rng.uniform([-1, 0], [3, 4], (4000, 2))
    a = b_true + w_true * np.exp(-((X - h_true) ** 2).sum(1) / (2 * ls_true ** 2))
    y = (rng.random(4000) < 1 / (1 + np.exp(-a))).astype(int)
    m = abhm(hinges=[[1.3, 1.75]], lengthscale=0.3, prune_empty=False,
                               prior_hinge_std=1.0, prior_weight_std=10.0, n_steps=400,
                               lr=0.05, tol=None, **FAST).fit(X, y)
    assert np.linalg.norm(m.hinges_[0] - h_true) < 0.1
    assert m.lengthscales_[0] == pytest.approx(ls_true, rel=0.15)
    assert m.weights_mean_[0] == pytest.approx(w_true, rel=0.3)
    assert m.bias_mean_ == pytest.approx(b_true, abs=0.6)


def test_hinges_move_onto_a_wall():
    X, y = wall_scene(2000, thickness=0.1)
    H0 = np.column_stack([np.full(8, 2.25), np.linspace(0.25, 3.75, 8)])  # 0.25 m off the wall
    m = abhm(hinges=H0, lengthscale=0.25, prior_hinge_std=1.0, n_steps=250,
                               lr=0.05, tol=None, **FAST).fit(X, y)
    assert np.median(np.abs(m.hinges_[:, 0] - 2.0)) < 0.12


def test_fit_predicts_the_scene_and_exports_a_kernel_map():
    X, y = wall_scene(1500)
    # 300 steps: with the tight bias prior, free space is carried by kernels and takes longer
    m = abhm(n_steps=300, tol=0.01, **FAST).fit(X, y)
    assert m.n_kernels_ == len(m.hinges_) == len(m.gammas_) == len(m.weights_var_)
    Xq = np.array([[2.0, 2.0], [0.5, 2.0], [3.5, 1.0]])
    p = m.predict_proba(Xq)
    assert p.shape == (3, 2) and np.allclose(p.sum(1), 1)
    assert p[0, 1] > 0.5 and p[1, 1] < 0.2 and p[2, 1] < 0.2
    km = m.to_kernel_map()
    assert isinstance(km, KernelMap) and len(km) == m.n_kernels_
    np.testing.assert_allclose(km.predict_proba(Xq), p)
    np.testing.assert_allclose(km.gammas, np.exp(m.log_gamma_loc_))
    pp, sd = m.predict_std(Xq)
    np.testing.assert_allclose(pp, p[:, 1])
    assert (sd > 0).all() and (sd < 0.5).all()
    pm, sdm = m.predict_std(Xq, method="mc", n_samples=16)
    assert np.abs(pm - pp).max() < 0.15 and (sdm >= 0).all()
    np.testing.assert_allclose(m.predict_proba(Xq, method="mc", n_samples=16)[:, 1], pm)
    assert set(m.predict(Xq)) <= {0, 1}


def test_minibatches_and_float64_fit():
    X, y = wall_scene(1200)
    m = abhm(batch_size=300, n_steps=60, tol=None, dtype="float64",
                               **FAST).fit(X, y)
    assert m.predict_proba([[2.0, 2.0]])[0, 1] > 0.6
    assert m.n_neighbour_builds_ >= 1


def test_same_seed_same_fit():
    X, y = wall_scene(500)
    a = abhm(n_steps=30, tol=None, **FAST).fit(X, y)
    b = abhm(n_steps=30, tol=None, **FAST).fit(X, y)
    np.testing.assert_array_equal(a.hinges_, b.hinges_)
    np.testing.assert_array_equal(a.elbo_history_, b.elbo_history_)
    c = abhm(n_steps=30, tol=None, random_state=1).fit(X, y)
    assert not np.array_equal(a.weights_mean_, c.weights_mean_)


_FIT_DIGEST = """
import hashlib, numpy as np, torch
torch.set_num_threads(1)
from potmap.models.abhm import AutomorphingHilbertMap, ObjectiveConfig, TiledABHM
rng = np.random.default_rng(0)
X = rng.uniform(0, 4, (400, 2)); y = (np.abs(X[:, 0] - 2) < 0.2).astype(int)
m = AutomorphingHilbertMap(objective=ObjectiveConfig(n_steps=15), random_state=3).fit(X, y)
t = TiledABHM(AutomorphingHilbertMap(objective=ObjectiveConfig(n_steps=8)), region_size=2.0,
              border=0.5,
              random_state=3).fit(X, y).kernel_map_
arrays = (m.hinges_, m.hinge_scales_, m.log_gamma_loc_, m.weights_mean_, m.weights_var_,
          m.elbo_history_, t.hinges, t.gammas, t.weight_mean, t.weight_var)
print(hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest())
"""


def test_same_seed_same_fit_in_separate_processes():
    """Bit-identical fits in two interpreters with different hash seeds (one torch thread)."""
    digests = digests_under_hash_seeds(_FIT_DIGEST)
    assert digests[0] == digests[1]


def test_warns_with_the_fix_when_not_converged():
    X, y = wall_scene(400)
    with pytest.warns(ConvergenceWarning, match="increase objective.n_steps or objective.lr"):
        abhm(n_steps=5, tol=0.01, **FAST).fit(X, y)


def test_nothing_touches_a_gpu():
    code = ("import numpy as np, torch; import potmap.models.abhm as a; "
            "X = np.random.default_rng(0).uniform(0, 4, (200, 2)); y = (X[:, 0] > 2) * 1; "
            "a.AutomorphingHilbertMap(n_steps=3, tol=None).fit(X, y); "
            "print(torch.cuda.is_initialized())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------------------- tiles
def test_tiles_join_without_seams():
    """A soft wall along y = 2 crosses the tile border x = 4: there the tiled fit agrees with a
    single fit as well as it does inside the tiles (the joined map is one sum of kernels, so it
    is continuous; a seam would be a band of disagreement along the border)."""
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, (5000, 2)) * [8.0, 4.0]
    a = -4 + 8 * np.exp(-(X[:, 1] - 2.0) ** 2 / (2 * 0.3 ** 2))
    y = (rng.random(5000) < 1 / (1 + np.exp(-a))).astype(int)
    est = abhm(n_steps=150, tol=None, **FAST)
    tiled = TiledABHM(est, region_size=4.0, border=3.0, random_state=0).fit(X, y)
    assert len(tiled.tiles_) == 2
    single = AutomorphingHilbertMap(**est.get_params(deep=False)).set_params(
        posterior__bias=tiled.bias_).fit(X, y)
    yy = np.linspace(0.5, 3.5, 61)

    def diff(x0):
        line = np.column_stack([np.full_like(yy, x0), yy])
        return np.abs(tiled.predict_proba(line)[:, 1] - single.predict_proba(line)[:, 1])

    at_border, inside = diff(4.0), np.concatenate([diff(2.0), diff(6.0)])
    assert at_border.mean() < 0.06 and at_border.max() < 0.3
    assert at_border.mean() < 2 * inside.mean() + 0.01
    km = tiled.to_kernel_map()
    assert set(np.unique(km.extra["tile"])) == {0, 1}
    # each tile kept about its half of the kernels
    counts = np.bincount(km.extra["tile"])
    assert counts.min() > 0.3 * counts.sum()
    # one bias for the whole map: learned on the fuller tile, fixed on the other
    assert km.bias_mean == tiled.bias_ and km.bias_var == tiled.bias_var_ > 0


def test_on_region_gets_the_map_joined_so_far():
    """After each fitted tile, ``on_region`` gets the kernels of the tiles done, joined with
    the shared bias; after the last it is the final map."""
    rng = np.random.default_rng(1)
    X = rng.uniform(0, 1, (3000, 2)) * [12.0, 4.0]
    y = (np.abs(X[:, 1] - 2.0) < 0.4).astype(int)
    seen = []
    tiled = TiledABHM(abhm(n_steps=20, tol=None, **FAST), region_size=4.0,
                      border=1.0, random_state=0).fit(
        X, y, on_region=lambda done, total, km: seen.append((done, total, km)))
    assert len(tiled.tiles_) == 3
    assert [(d, t) for d, t, _ in seen] == [(1, 3), (2, 3), (3, 3)]
    tiles_so_far = [sorted(set(km.extra["tile"].tolist())) for _, _, km in seen]
    assert [len(t) for t in tiles_so_far] == [1, 2, 3]
    assert set(tiles_so_far[0]) < set(tiles_so_far[1]) < set(tiles_so_far[2]) == {0, 1, 2}
    assert all(km.bias_mean == tiled.bias_ for _, _, km in seen)  # the pilot learns it first
    final = tiled.to_kernel_map()
    np.testing.assert_array_equal(seen[-1][2].hinges, final.hinges)
    P = rng.uniform(0, 1, (200, 2)) * [12.0, 4.0]
    np.testing.assert_array_equal(seen[-1][2].predict_std(P)[1], tiled.predict_std(P)[1])
    # a partial map differs from the final one where its missing tiles are
    assert not np.allclose(seen[0][2].predict_std(P)[0], tiled.predict_std(P)[0])


def test_fit_abhm_scans_on_a_scan_sequence():
    angles = np.linspace(-np.pi, np.pi, 90, endpoint=False)
    scans = []
    for k in range(6):
        pose = np.array([1.0 + 0.3 * k, 2.0, 0.0])
        # a square room 6 x 4 m: range to the walls
        c, s = np.cos(angles), np.sin(angles)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (6 - pose[0]) / c, np.where(c < 0, -pose[0] / c, np.inf))
            ty = np.where(s > 0, (4 - pose[1]) / s, np.where(s < 0, -pose[1] / s, np.inf))
        scans.append(Scan(pose, angles, np.minimum(tx, ty), max_range=10.0))
    model = fit_abhm_scans(ScanSequence(scans), region_size=4.0, border=1.5,
                           objective=ObjectiveConfig(n_steps=40), random_state=0)
    assert isinstance(model, TiledABHM) and len(model) > 0
    p = model.predict_proba([[3.0, 2.0], [6.0, 2.0]])[:, 1]
    assert p[0] < 0.3 and p[1] > 0.5
    with pytest.raises(ValidationError, match="unknown ABHM parameter"):
        fit_abhm_scans(ScanSequence(scans), n_stepz=3)


# ---------------------------------------------------------------------------- files
def test_save_load_round_trip(tmp_path):
    X, y = wall_scene(600)
    m = abhm(n_steps=40, tol=None, **FAST).fit(X, y)
    path = m.save(tmp_path / "abhm.npz")
    m2 = AutomorphingHilbertMap.load(path)
    Xq = np.random.default_rng(1).uniform(0, 4, (50, 2))
    np.testing.assert_array_equal(m2.predict_proba(Xq), m.predict_proba(Xq))
    for k in ("hinges_", "hinge_scales_", "gammas_", "log_gamma_scales_", "weights_mean_",
              "weights_var_", "initial_hinges_", "elbo_history_"):
        np.testing.assert_array_equal(getattr(m2, k), getattr(m, k))
    assert m2.get_params()["objective__n_steps"] == 40 and m2.n_iter_ == m.n_iter_
    assert m2.get_params(deep=False) == m.get_params(deep=False)
    assert load(path).n_kernels_ == m.n_kernels_
    with np.load(path, allow_pickle=False) as z:
        assert "__format__" in z.files

    t = TiledABHM(abhm(n_steps=30, tol=None, **FAST), region_size=2.0,
                  border=1.0, random_state=0).fit(X, y)
    tp = t.save(tmp_path / "tiled.npz")
    t2 = load(tp)
    assert isinstance(t2, TiledABHM) and len(t2.tiles_) == len(t.tiles_)
    np.testing.assert_array_equal(t2.predict_proba(Xq), t.predict_proba(Xq))
    np.testing.assert_array_equal(t2.predict_std(Xq, method="mc", n_samples=4)[1],
                                  t.predict_std(Xq, method="mc", n_samples=4)[1])

    # a BHM file is not an ABHM file
    bhm = BayesianHilbertMap(hinge_spacing=1.0).fit(X, y).save(tmp_path / "bhm.npz")
    with pytest.raises(FileFormatError, match="expected a potmap 'abhm'"):
        AutomorphingHilbertMap.load(bhm)
    with pytest.raises(FileFormatError, match="not an ABHM file"):
        load(bhm)


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("X, y, match", [
    (np.zeros((0, 2)), np.zeros(0), "empty"),
    (np.array([[0.0, np.nan], [1.0, 1.0]]), np.array([0, 1]), "non-finite"),
    (np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([1, 1]), "one class only"),
    (np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([0, 0]), "one class only"),
    (np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([0, 2]), "only 0"),
    (np.zeros((3, 3)), np.zeros(3), "shape"),
])
def test_bad_data_is_rejected(X, y, match):
    with pytest.raises(ValidationError, match=match):
        abhm(**FAST).fit(X, y)


@pytest.mark.parametrize("param, value", [
    ("prior_hinge_std", 0.0), ("prior_hinge_std", -1.0), ("prior_gamma_shape", 0.0),
    ("prior_gamma_rate", -2.0), ("prior_weight_std", 0.0), ("hinge_spacing", 0.0),
    ("lengthscale", -0.1), ("n_samples", 0), ("n_steps", 0), ("lr", 0.0), ("init", "random"),
    ("dtype", "float16"), ("bias", "yes"), ("prior_weight_std", float("nan")),
])
def test_bad_parameters_are_rejected(param, value):
    X, y = wall_scene(100)
    with pytest.raises(ValidationError, match=param):
        abhm(**{param: value}, **FAST).fit(X, y)


def test_unfitted_and_bad_tile_parameters():
    with pytest.raises(NotFittedError):
        AutomorphingHilbertMap().predict_proba([[0.0, 0.0]])
    with pytest.raises(NotFittedError):
        TiledABHM().predict_proba([[0.0, 0.0]])
    X, y = wall_scene(100)
    with pytest.raises(ValidationError, match="bias=True"):
        TiledABHM(bias=True).fit(X, y)
    with pytest.raises(ValidationError, match="region_size"):
        TiledABHM(region_size=0).fit(X, y)
    with pytest.raises(ValidationError, match="unknown parameter"):
        AutomorphingHilbertMap().set_params(steps=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValidationError, match="one class only"):
            TiledABHM().fit(X, np.zeros(100, dtype=int))
