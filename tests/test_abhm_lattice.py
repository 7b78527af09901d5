"""The ABHM background's untouched lattice hinges as a compact lattice prior
(:class:`potmap.data.lattice.LatticePrior`) instead of kernels: the same training and
predictions as the all-kernel background, fewer kernels, files old and new, exports."""

import json
import warnings

import numpy as np
import pytest

from conftest import abhm
from potmap.data.lattice import LatticePrior
from potmap.errors import FileFormatError, ValidationError
from potmap.io.atomic import save_npz
from potmap.models.abhm import TiledABHM, load
from potmap.models.abhm.background import (
    background_params,
    chunks,
    fit_background,
    fixed_geometry,
)
from potmap.models.bhm import BayesianHilbertMap
from potmap.models.kernel_map import KernelMap

pytestmark = pytest.mark.filterwarnings("ignore::potmap.errors.ConvergenceWarning")


def two_rooms(seed=0):
    """Data in x < 1 and x > 3 only: the background's lattice has untouched hinges between."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 4, (1200, 2))
    X = X[(X[:, 0] < 1) | (X[:, 0] > 3)]
    y = ((np.abs(X[:, 0] - 0.5) < 0.1) | (np.abs(X[:, 0] - 3.5) < 0.1)).astype(float)
    return X, y


def all_kernel_background(X, y):
    """The background as it was before the lattice prior: every lattice hinge a kernel."""
    b = BayesianHilbertMap(**background_params("bhm", 3.5))
    for sl in chunks(X.shape[0]):
        b.partial_fit(X[sl], y[sl])
    return b, fixed_geometry(b.to_kernel_map(untouched=True))


@pytest.fixture(scope="module")
def fitted():
    X, y = two_rooms()
    b, old_bg = all_kernel_background(X, y)
    new_bg = fit_background(X, y, "bhm", 3.5)
    old = abhm(n_steps=10, tol=None, random_state=0)._fit(X, y, old_bg)
    new = abhm(n_steps=10, tol=None, random_state=0).fit(X, y)
    Xq = np.random.default_rng(1).uniform(-1, 5, (2000, 2))
    return X, y, b, old_bg, new_bg, old, new, Xq


def test_the_lattice_background_predicts_as_the_all_kernel_one_with_fewer_kernels(fitted):
    X, y, b, old_bg, new_bg, old, new, Xq = fitted
    assert len(new_bg) + new_bg.n_untouched == len(old_bg) and new_bg.n_untouched > len(new_bg)
    assert new.n_background_kernels_ == len(new_bg) < len(old_bg)
    for got, want in zip(new_bg.predict_logit(Xq), b.predict_logit(Xq), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    for got, want in zip(new.predict_logit(Xq), old.predict_logit(Xq), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(new.predict_proba(Xq), old.predict_proba(Xq), atol=1e-10)
    # between the rooms (inside the data's extent) the variance is the lattice's
    gap = (np.abs(Xq[:, 0] - 2.0) < 0.4) & (np.abs(Xq[:, 1] - 2.0) < 1.5)
    assert (new_bg.lattice_variance(Xq[gap]) > 1.0).all()
    assert new.to_kernel_map().bounds() == old.to_kernel_map().bounds()


def test_training_is_unchanged_the_untouched_hinges_are_beyond_every_training_point(fitted):
    X, y, b, old_bg, new_bg, old, new, Xq = fitted
    assert not new_bg.lattice_variance(X).any()  # exactly 0 at every point the BHM absorbed
    for k in ("hinges_", "weights_mean_", "weights_var_", "log_gamma_loc_", "elbo_history_"):
        np.testing.assert_array_equal(getattr(new, k), getattr(old, k))


def test_mc_prediction_adds_the_lattice_variance():
    from potmap.models.abhm import mc_predict

    X, y = two_rooms()
    m = abhm(n_steps=5, tol=None, random_state=0).fit(X, y)
    Xq = np.column_stack([np.full(5, 2.0), np.linspace(0.5, 3.5, 5)])  # in the gap
    p, sd = m.predict_std(Xq, method="mc", n_samples=4)
    np.testing.assert_allclose(p, m.predict_std(Xq)[0], atol=0.05)
    km = m.to_kernel_map()
    extra = km.lattice_variance(Xq)
    assert (extra > 20.0).all()  # the BHM's prior variance between the rooms
    args = (Xq, km.hinges, km.extra["hinge_scale"], km.extra["log_gamma_loc"],
            km.extra["log_gamma_scale"], km.weight_mean, km.weight_var, km.bias_mean,
            km.bias_var)
    with_it = mc_predict(*args, cutoff=km.cutoff, n_samples=4, rng=np.random.default_rng(0),
                         extra_var=extra)[1]
    without = mc_predict(*args, cutoff=km.cutoff, n_samples=4, rng=np.random.default_rng(0))[1]
    assert (with_it > without).all()


def test_with_lattice_kernels_select_and_concatenate(fitted):
    X, y, b, old_bg, new_bg, old, new, Xq = fitted
    km = new.to_kernel_map()
    full = km.with_lattice_kernels()
    assert len(full) == len(old.to_kernel_map()) and full.n_untouched == 0
    # what stays a lattice lies beyond the windows: the prior far from the map
    assert all(lp.unbounded for lp in full.lattices)
    np.testing.assert_array_equal(full.extra["log_gamma_loc"][len(km):],
                                  np.log(full.gammas[len(km):]))
    assert not full.extra["hinge_scale"][len(km):].any()
    assert (new_bg.with_lattice_kernels().extra["tile"] == -1).all()
    for got, want in zip(full.predict_logit(Xq), km.predict_logit(Xq), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    assert km.select(np.arange(3)).lattices == km.lattices
    both = KernelMap.concatenate([new_bg, new_bg])
    assert len(both.lattices) == 2 * len(new_bg.lattices)
    np.testing.assert_allclose(both.lattice_variance(Xq), 2 * new_bg.lattice_variance(Xq))


def test_tiled_abhm_carries_the_lattices_and_its_files_round_trip(tmp_path, fitted):
    X, y, *_ , Xq = fitted
    t = TiledABHM(abhm(n_steps=5, tol=None), region_size=2.0, border=1.0,
                  random_state=0).fit(X, y)
    km = t.kernel_map_
    assert km.lattices and km.n_untouched > 0
    t2 = load(t.save(tmp_path / "tiled.npz"))
    np.testing.assert_array_equal(t2.predict_proba(Xq), t.predict_proba(Xq))
    np.testing.assert_array_equal(t2.predict_std(Xq, method="mc", n_samples=2)[1],
                                  t.predict_std(Xq, method="mc", n_samples=2)[1])
    # a version-1 tiled file held the untouched hinges as kernels: it still loads and predicts
    full = km.with_lattice_kernels()
    path = t.save(tmp_path / "v2.npz")
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["__format__"]))
    meta = {k: v for k, v in header["meta"].items() if k != "lattices"}
    arrays = {"hinges": full.hinges, "gammas": full.gammas, "weight_mean": full.weight_mean,
              "weight_var": full.weight_var, **{f"extra__{k}": v for k, v in full.extra.items()}}
    t1 = load(save_npz(tmp_path / "v1.npz", kind="abhm-tiled", version=1, meta=meta,
                       arrays=arrays))
    assert t1.kernel_map_.lattices == ()
    # the same inside the lattices' windows (beyond them a version-1 file knew no prior)
    inside = full.lattice_variance(Xq) == 0
    assert inside.mean() > 0.5
    np.testing.assert_allclose(t1.predict_proba(Xq[inside]), t.predict_proba(Xq[inside]),
                               atol=1e-10)


def test_abhm_files_round_trip_and_version_2_files_still_load(tmp_path, fitted):
    X, y, b, old_bg, new_bg, old, new, Xq = fitted
    m2 = load(new.save(tmp_path / "abhm.npz"))
    assert m2.n_background_kernels_ == new.n_background_kernels_
    assert m2.background_.n_untouched == new_bg.n_untouched
    np.testing.assert_array_equal(m2.predict_proba(Xq), new.predict_proba(Xq))
    # version 2: the background's every hinge as a kernel, no lattices
    path = old.save(tmp_path / "old.npz")
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["__format__"]))
        arrays = {k: z[k] for k in z.files if k != "__format__"}
    # (what lattices it has lie beyond the windows: the prior far away, unknown to version 2)
    assert all(lp["unbounded"] for lp in header["meta"]["background_lattices"])
    del header["meta"]["background_lattices"]
    v2 = load(save_npz(tmp_path / "v2.npz", kind="abhm", version=2, meta=header["meta"],
                       arrays=arrays))
    assert v2.n_background_kernels_ == len(old_bg) and v2.background_.lattices == ()
    inside = old_bg.lattice_variance(Xq) == 0
    assert inside.mean() > 0.5
    np.testing.assert_allclose(v2.predict_proba(Xq[inside]), new.predict_proba(Xq[inside]),
                               atol=1e-10)
    # a damaged lattice mask is a clear file error
    path = new.save(tmp_path / "bad.npz")
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["__format__"]))
        arrays = {k: z[k] for k in z.files if k != "__format__"}
    arrays["background_lattice0__touched"] = arrays["background_lattice0__touched"][:-1]
    bad = save_npz(tmp_path / "bad2.npz", kind="abhm", version=3, meta=header["meta"],
                   arrays=arrays)
    with pytest.raises(FileFormatError, match="background_lattice0__touched"):
        load(bad)


def test_kernel_map_files_carry_the_lattices_and_version_1_still_loads(tmp_path, fitted):
    *_, new_bg, old, new, Xq = fitted
    km = new.to_kernel_map()
    back = KernelMap.load(km.save(tmp_path / "km.npz"))
    assert len(back) == len(km) and back.n_untouched == km.n_untouched
    for got, want in zip(back.predict_logit(Xq), km.predict_logit(Xq), strict=True):
        np.testing.assert_array_equal(got, want)
    plain = KernelMap([[0.0, 0.0]], [1.0], [2.0], [0.1])
    v1 = save_npz(tmp_path / "v1.npz", kind="kernel-map", version=1,
                  meta={"bias_mean": 0.0, "bias_var": 0.0, "cutoff": 3.5},
                  arrays={"hinges": plain.hinges, "gammas": plain.gammas,
                          "weight_mean": plain.weight_mean, "weight_var": plain.weight_var})
    old_file = KernelMap.load(v1)
    assert old_file.lattices == () and len(old_file) == 1


def test_exports_and_tile_stores_see_the_lattices(tmp_path, fitted):
    from potmap.export import rasterize
    from potmap.mapping.tiles import TileStore

    *_, new, Xq = fitted
    km = new.to_kernel_map()
    r_new = rasterize(km, resolution=0.25)
    r_full = rasterize(km.with_lattice_kernels(), resolution=0.25)
    np.testing.assert_allclose(r_new.std, r_full.std, atol=1e-10)
    np.testing.assert_allclose(r_new.probability, r_full.probability, atol=1e-10)
    own = new._own_kernel_map()
    store = TileStore(tmp_path / "s", tile_size=2.0)
    store.add(KernelMap(km.hinges, km.gammas, km.weight_mean, km.weight_var, km.bias_mean,
                        km.bias_var, km.cutoff, {}, km.lattices, **km.bias_support), scan_ids=0)
    assert len(store.to_kernel_map()) == len(km) + km.n_untouched > len(own)
    inside = km.with_lattice_kernels().lattice_variance(Xq) == 0  # within the windows
    assert inside.mean() > 0.5
    np.testing.assert_allclose(store.predict_logit(Xq[inside])[1],
                               km.predict_logit(Xq[inside])[1], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kw, match", [
    ({"spacing": 0.0}, "spacing must be a finite number > 0"),
    ({"gamma": float("nan")}, "gamma must be a finite number > 0"),
    ({"prior_var": -1.0}, "prior_var must be"),
    ({"shape": (0, 2)}, "shape must be two integers >= 1"),
    ({"origin": (0.0,)}, "origin must be two finite numbers"),
    ({"touched": np.zeros(3, bool)}, r"touched must have shape \(4,\)"),
    ({"touched": np.zeros(4)}, "touched must be a bool array"),
])
def test_bad_lattice_priors_name_the_parameter(kw, match):
    args = {"origin": (0.0, 0.0), "spacing": 1.0, "shape": (2, 2), "gamma": 2.0,
            "prior_var": 30.0, "touched": np.zeros(4, bool), **kw}
    with pytest.raises(ValidationError, match=match):
        LatticePrior(**args)


def test_bad_lattices_and_untouched_values_are_clear_errors(fitted):
    b = fitted[2]
    with pytest.raises(ValidationError, match="lattices must hold LatticePrior"):
        KernelMap([[0.0, 0.0]], [1.0], [2.0], [0.1], lattices=[1])
    with pytest.raises(ValidationError, match="untouched must be False, True or 'lattice'"):
        b.to_kernel_map(untouched="all")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        km = b.to_kernel_map(untouched="lattice")
    assert len(km) == len(b.to_kernel_map())  # the same touched hinges as the default
