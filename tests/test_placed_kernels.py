"""Placed kernels: free-form basis functions of a BHM, and RePOT built on them."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from potmap.errors import ConvergenceWarning, ValidationError
from potmap.features import lengthscale_to_gamma
from potmap.models.bhm import BayesianHilbertMap, PlacedKernels
from potmap.models.kernel_map import KernelMap
from potmap.transport import OnlineRePOT


def _room(seed: int = 0, n: int = 600):
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 6, (n, 2))
    y = (X[:, 0] > 5.0).astype(float)  # a thick wall at x > 5
    return X, y


def test_fusion_keeps_one_kernel_per_cell_and_never_resets_a_held_one():
    pk = PlacedKernels(cell=1.0)
    # three copies of one source kernel in one cell: one kernel, precision-weighted mean,
    # average (not summed) precision
    assert pk.add([[0.2, 0.2], [0.3, 0.3], [0.4, 0.4]], [2.0, 2.0, 2.0], [1.0, 2.0, 3.0],
                  [1.0, 0.5, 1.0]) == 1
    np.testing.assert_allclose(pk.mean, [(1 + 4 + 3) / (1 + 2 + 1)])
    np.testing.assert_allclose(pk.prec, [(1 + 2 + 1) / 3])
    np.testing.assert_allclose(pk.hinges, [[0.3, 0.3]])
    pk.mean[:] = -7.0  # as if data had moved it
    assert pk.add([[0.5, 0.5], [5.0, 5.0]], [2.0, 2.0], [9.0, 1.0], [1.0, 1.0]) == 1
    assert len(pk) == 2 and pk.mean[0] == -7.0
    pk.reset_to_prior()
    assert pk.mean[0] == pytest.approx(2.0)
    for bad in (dict(hinges=[[0.0, 0.0]], gammas=[0.0], mean=[1.0], var=[1.0]),
                dict(hinges=[[0.0, 0.0]], gammas=[1.0], mean=[np.nan], var=[1.0]),
                dict(hinges=[[0.0, 0.0]], gammas=[1.0], mean=[1.0, 2.0], var=[1.0])):
        with pytest.raises(ValidationError):
            pk.add(**bad)
    with pytest.raises(ValidationError, match="cell"):
        PlacedKernels(cell=0.0)


def test_placed_kernels_are_weights_of_the_map_in_predictions_kernel_maps_and_files(tmp_path):
    X, y = _room()
    m = BayesianHilbertMap(hinge_spacing=0.5)
    g = float(lengthscale_to_gamma(0.4))
    # a wall the data never reach (x = 12) and a wrong kernel where the data are
    assert m.add_kernels([[12.0, 3.0], [2.0, 3.0]], [g, g], [5.0, 5.0], [0.05, 1.0]) == 2
    for s in range(0, len(X), 100):
        m.partial_fit(X[s:s + 100], y[s:s + 100])
    p = m.predict_proba([[12.0, 3.0], [2.0, 3.0], [5.8, 3.0]])[:, 1]
    assert p[0] > 0.8          # the placed wall, where no data were
    assert p[1] < 0.2          # the data overrule the wrong placed kernel
    assert p[2] > 0.8
    Q = np.random.default_rng(1).uniform(-5, 20, (300, 2))
    mean, var = m.predict_logit(Q)
    km = m.to_kernel_map(untouched="lattice")
    km_mean, km_var = km.predict_logit(Q)
    np.testing.assert_allclose(km_mean, mean, atol=1e-10)
    np.testing.assert_allclose(km_var, var, atol=1e-10)
    back = BayesianHilbertMap.load(m.save(tmp_path / "m.npz"))
    np.testing.assert_allclose(back.predict_logit(Q)[0], mean, atol=1e-12)
    np.testing.assert_allclose(back.placed_.prior_mean, m.placed_.prior_mean)
    back.partial_fit(X[:50], y[:50])  # and it goes on learning
    # a batch fit starts the placed kernels from their priors again
    f1 = BayesianHilbertMap(hinge_spacing=0.5)
    f1.add_kernels([[12.0, 3.0]], [g], [5.0], [0.05])
    f1.fit(X, y)
    f2 = BayesianHilbertMap(hinge_spacing=0.5)
    f2.add_kernels([[12.0, 3.0]], [g], [5.0], [0.05])
    f2.fit(X[:10], y[:10]).fit(X, y)
    np.testing.assert_allclose(f1.placed_.mean, f2.placed_.mean)


def test_a_bhm_file_without_placed_kernels_reads_back(tmp_path):
    from potmap.io.atomic import load_npz, save_npz

    X, y = _room()
    m = BayesianHilbertMap(hinge_spacing=0.5).fit(X, y)
    back = BayesianHilbertMap.load(m.save(tmp_path / "m.npz"))
    assert back.placed_ is None
    # a version-3 file (before placed kernels) reads back as the same map
    meta, arr = load_npz(tmp_path / "m.npz", kind="bhm", versions=(4,))
    save_npz(tmp_path / "v3.npz", kind="bhm", version=3, meta=meta, arrays=dict(arr))
    old = BayesianHilbertMap.load(tmp_path / "v3.npz")
    assert old.placed_ is None
    np.testing.assert_allclose(old.predict_logit(X[:20])[0], m.predict_logit(X[:20])[0])


def test_add_kernels_refuses_what_it_cannot_do():
    with pytest.raises(ValidationError, match="covariance"):
        BayesianHilbertMap(covariance="full").add_kernels([[0.0, 0.0]], [1.0], [1.0], [1.0])
    m = BayesianHilbertMap()
    m.add_kernels([[0.0, 0.0]], [1.0], [1.0], [1.0], cell=0.5)
    with pytest.raises(ValidationError, match="cell"):
        m.add_kernels([[3.0, 0.0]], [1.0], [1.0], [1.0], cell=1.0)
    with pytest.raises(ValidationError, match="cell"):
        BayesianHilbertMap().add_kernels([[0.0, 0.0]], [1.0], [1.0], [1.0], cell=-1.0)


def test_repot_without_transported_kernels_is_bhm_exactly():
    """The no-transport ablation: the same lattices, prior, points and update."""
    X, y = _room(2, 900)
    empty = KernelMap(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))
    rep = OnlineRePOT(None)
    bhm = BayesianHilbertMap()
    for s in range(0, len(X), 150):
        rep.absorb(empty, X[s:s + 150], y[s:s + 150])
        bhm.partial_fit(X[s:s + 150], y[s:s + 150])
    Q = np.random.default_rng(3).uniform(-3, 9, (400, 2))
    for a, b in zip(rep.predict_logit(Q), bhm.predict_logit(Q), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_repot_places_transported_kernels_with_their_widths():
    X, y = _room()
    g = np.array([float(lengthscale_to_gamma(0.3)), float(lengthscale_to_gamma(1.5))])
    km = KernelMap([[12.0, 3.0], [20.0, 3.0]], g, [4.0, 4.0], [0.1, 0.1])
    rep = OnlineRePOT(None).absorb(km, X, y)
    assert rep.n_primed_ == 2
    pk = rep.bhm_.placed_
    np.testing.assert_allclose(np.sort(pk.gammas), np.sort(g))  # widths carried, not snapped
    # 1.2 m from its hinge the wide kernel still speaks, the narrow one is silent
    p = rep.predict_proba([[12.0, 3.0], [12.0, 4.2], [20.0, 4.2]])[:, 1]
    assert p[0] > 0.65 and p[2] > 0.65 and abs(p[1] - 0.5) < 0.1, p
    # the same kernels again (an overlapping keyframe) add nothing
    rep.absorb(km, np.zeros((0, 2)), np.zeros(0))
    assert rep.n_primed_ == 2 and len(rep.bhm_.placed_) == 2


def test_repot_warns_when_the_atoms_carry_one_kernel_width(town_transfer):
    atoms, tgt = town_transfer  # BHM sources: every kernel one width
    with pytest.warns(UserWarning, match="build the atoms from ABHM sources"):
        OnlineRePOT(atoms).fit(tgt[:1])
    with warnings.catch_warnings():  # the lattice projections do not use the widths
        warnings.simplefilter("error", UserWarning)
        warnings.filterwarnings("ignore", category=ConvergenceWarning)
        OnlineRePOT(atoms, projection="sample", prior_var=10.0, var_scale=100.0).fit(tgt[:1])
