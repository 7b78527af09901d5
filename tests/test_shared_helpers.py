"""The helpers that each numeric idea now has once."""

from __future__ import annotations

import numpy as np
import pytest

from potmap._threads import torch_threads
from potmap.data.raster import MapRaster, check_area, grid_shape, model_bounds, raster
from potmap.errors import ValidationError
from potmap.export import rasterize
from potmap.models import KernelMap
from potmap.models.jj import jj_lambda, jj_system, pcg


def test_one_cell_convention_for_rasters_and_exports():
    km = KernelMap([[1.0, 1.0]], [2.0], [6.0], [0.01])
    area = (0.0, 0.0, 2.0, 1.1)
    pts, shape = raster(area, 0.5)
    assert shape == grid_shape(area, 0.5) == (3, 4)  # covers the area: ceil(1.1 / 0.5) rows
    r = rasterize(km, area=area, resolution=0.5)
    assert r.probability.shape == shape
    np.testing.assert_array_equal(r.cell_centres(), pts)
    np.testing.assert_allclose(pts[0], [0.25, 0.25])
    assert isinstance(r, MapRaster)
    assert model_bounds(km) == (1.0, 1.0, 1.0, 1.0)
    with pytest.raises(ValidationError, match="area"):
        check_area((0, 0, 0, 1))


def test_kernel_map_concatenate_keeps_order_extras_and_bias():
    a = KernelMap([[0.0, 0.0]], [1.0], [2.0], [0.1], extra={"scan": [0]}, cutoff=3.0)
    b = KernelMap([[1.0, 0.0], [2.0, 0.0]], [1.5, 2.0], [3.0, 4.0], [0.2, 0.3],
                  extra={"scan": [1, 1]})
    c = KernelMap.concatenate([a, b], bias_mean=-1.0, bias_var=0.5)
    np.testing.assert_array_equal(c.hinges, [[0, 0], [1, 0], [2, 0]])
    np.testing.assert_array_equal(c.weight_mean, [2.0, 3.0, 4.0])
    np.testing.assert_array_equal(c.extra["scan"], [0, 1, 1])
    assert (c.bias_mean, c.bias_var, c.cutoff) == (-1.0, 0.5, 3.0)
    assert KernelMap.concatenate([a, b], extra_keys=()).extra == {}
    with pytest.raises(ValidationError, match="at least one"):
        KernelMap.concatenate([])


def test_torch_threads_restores_the_previous_count():
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before


def test_jj_step_solves_the_mean_field_system():
    rng = np.random.default_rng(0)
    F = rng.normal(size=(30, 5))
    p0 = np.full(5, 2.0)
    xi = np.abs(rng.normal(size=30))
    lam2, diag, matvec = jj_system(p0, F, F.T, (F * F).T, xi)
    np.testing.assert_allclose(lam2, 2 * jj_lambda(xi))
    P = np.diag(p0) + F.T @ (lam2[:, None] * F)
    np.testing.assert_allclose(diag, np.diag(P))
    b = rng.normal(size=5)
    x, _, res = pcg(matvec, b, diag, np.zeros(5), rtol=1e-12, maxiter=100)
    np.testing.assert_allclose(P @ x, b, atol=1e-9)
    assert jj_lambda(np.array([0.0]))[0] == 0.125


def test_figures_do_not_change_the_matplotlib_backend(tmp_path):
    matplotlib = pytest.importorskip("matplotlib")
    from potmap.plotting import new_figure, plot_map

    before = matplotlib.get_backend()
    km = KernelMap([[1.0, 1.0]], [2.0], [6.0], [0.01])
    out = plot_map(km, tmp_path / "m.png", area=(0, 0, 2, 2), resolution=0.1)
    assert out.read_bytes()[:4] == b"\x89PNG"
    fig = new_figure(figsize=(2, 2))
    fig.subplots().plot([0, 1], [0, 1])
    fig.savefig(tmp_path / "f.png")
    assert matplotlib.get_backend() == before


def test_validation_helpers_read_name_must_be_got_value():
    from potmap._validation import check_at_most, check_fraction, check_instance, check_optional
    from potmap.models.repot import RePOT
    from potmap.transport import OnlineRePOT

    assert check_optional(check_fraction, "f", None) is None
    assert check_optional(check_fraction, "f", 0.25) == 0.25
    with pytest.raises(ValidationError, match=r"^f must be in \[0, 1\], got 1\.5$"):
        check_optional(check_fraction, "f", 1.5)
    with pytest.raises(ValidationError, match=r"^f must be >= 0, got -0\.1$"):
        check_fraction("f", -0.1)
    with pytest.raises(ValidationError, match=r"^prior must be a KernelMap, got list$"):
        check_instance("prior", [], KernelMap)
    with pytest.raises(ValidationError, match=r"^min_var must be <= prior_var \(1\), got 2$"):
        check_at_most("min_var", 2, "prior_var", 1.0)
    # the estimators use them: one message shape, each parameter checked when a fit starts
    km = KernelMap([[0.0, 0.0]], [1.0], [1.0], [1.0])
    X, y = np.zeros((4, 2)), np.array([0, 1, 0, 1])
    for kw, msg in ((dict(pcg_rtol=0.0), r"pcg_rtol must be > 0, got 0\.0"),
                    (dict(fill_spacing="x"), r"fill_spacing must be a positive number, 'auto' "
                                             r"or None, got 'x'"),
                    (dict(fill_spacing=1.0, fill_lengthscale=-1), r"fill_lengthscale must be > 0"),
                    (dict(n_iter=0), r"n_iter must be >= 1, got 0")):
        with pytest.raises(ValidationError, match=msg):
            RePOT(km, **kw).fit(X, y)
    with pytest.raises(ValidationError, match=r"prior must be a KernelMap \(the transported "
                                              r"map\), got str"):
        RePOT("km").fit(X, y)
    with pytest.raises(ValidationError, match=r"min_var must be <= prior_var \(30\), got 40"):
        OnlineRePOT(min_var=40).absorb(km, X, y)
