"""The helpers that each numeric idea now has once (issue 15)."""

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
