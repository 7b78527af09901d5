"""Renamed keywords and modules keep working for one release, with a
DeprecationWarning that names the new name, and give the same results as the new names."""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from potmap.errors import ValidationError
from potmap.models import KernelMap
from potmap.sim import make_agents, make_route, make_world


@pytest.fixture()
def no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def test_make_route_seed_is_random_state():
    w = make_world("town2", seed=0)
    new = make_route(w, 40, random_state=5)
    with pytest.warns(DeprecationWarning, match=r"make_route\(seed=\).*use random_state="):
        old = make_route(w, 40, seed=5)
    np.testing.assert_array_equal(old.poses, new.poses)
    assert not np.array_equal(make_route(w, 40, random_state=6).poses, new.poses)
    # a Generator is what the name random_state promises (simulate passes one)
    g = make_route(w, 40, random_state=np.random.default_rng(5))
    assert g.poses.shape == (40, 3)
    with pytest.raises(ValidationError, match="give random_state= only"):
        make_route(w, 40, seed=5, random_state=6)


def test_make_agents_seed_is_random_state(no_warnings):
    w = make_world("town1", seed=0)
    new = make_agents(w, 3, random_state=2)
    positional = make_agents(w, 3, 2)  # the third positional argument is unchanged
    with pytest.warns(DeprecationWarning, match=r"make_agents\(seed=\).*use random_state="):
        old = make_agents(w, 3, seed=2)
    for a, b, c in zip(new, old, positional, strict=True):
        np.testing.assert_array_equal(a.path, b.path)
        np.testing.assert_array_equal(a.path, c.path)


def test_plot_map_bounds_is_area(tmp_path):
    from potmap.plotting import plot_map

    km = KernelMap([[0.0, 0.0], [1.0, 1.0]], [1.0, 1.0], [3.0, -3.0], [0.1, 0.1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = plot_map(km, tmp_path / "a.png", area=(0, 0, 2, 2), resolution=0.1)
    with pytest.warns(DeprecationWarning, match=r"plot_map\(bounds=\).*use area="):
        b = plot_map(km, tmp_path / "b.png", bounds=(0, 0, 2, 2), resolution=0.1)
    assert a.read_bytes() == b.read_bytes()
    c = plot_map(km, tmp_path / "c.png", area=(-3, -3, 2, 2), resolution=0.1)
    assert c.read_bytes() != a.read_bytes()
    with pytest.raises(ValidationError, match="give area= only"):
        plot_map(km, tmp_path / "d.png", bounds=(0, 0, 2, 2), area=(0, 0, 1, 1))


def test_plot_model_file_bounds_is_area(tmp_path):
    from potmap.api import plot_model_file

    p = KernelMap([[0.0, 0.0]], [1.0], [3.0], [0.1]).save(tmp_path / "km.npz")
    with pytest.warns(DeprecationWarning, match=r"plot_model_file\(bounds=\).*use area="):
        b = plot_model_file(p, tmp_path / "b.png", bounds=(-1, -1, 1, 1), resolution=0.1)
    a = plot_model_file(p, tmp_path / "a.png", area=(-1, -1, 1, 1), resolution=0.1)
    assert a.read_bytes() == b.read_bytes()


def test_abhm_tiles_module_is_regions():
    from potmap.models.abhm import TiledABHM, regions

    sys.modules.pop("potmap.models.abhm.tiles", None)
    with pytest.warns(DeprecationWarning, match=r"abhm\.tiles is deprecated.*abhm\.regions"):
        old = importlib.import_module("potmap.models.abhm.tiles")
    assert old.TiledABHM is TiledABHM is regions.TiledABHM
    assert old.fit_abhm_scans is regions.fit_abhm_scans


@pytest.mark.parametrize(("old", "new", "names"), [
    ("potmap.models.bhm_full", "potmap.models.bhm.full", ["update_full"]),
    ("potmap.models.bhm_files", "potmap.models.bhm.files",
     ["KIND", "VERSION", "load_bhm", "save_bhm"]),
    ("potmap.models.placed_kernels", "potmap.models.bhm.placed", ["PlacedKernels"]),
    ("potmap.models.bhm_kernel_map", "potmap.models.bhm.to_kernel_map", ["kernel_map_of"]),
    ("potmap.transport.repot", "potmap.models.repot", ["RePOT", "point_ids", "refine_map"]),
    ("potmap.transport.mapping", "potmap.transport.displacement",
     ["barycentric_map", "nearest_displacement", "knn_displacement", "out_of_sample_map",
      "OOS_MAPS", "SinkhornTransport"]),
    ("potmap.evaluation.pipeline", "potmap.evaluation.runs",
     ["Run", "run_sequential", "test_train_distances"]),
    ("potmap.evaluation.transfer", "potmap.evaluation.transport_runs",
     ["TRANSFER_MODELS", "run_transfer"]),
])
def test_moved_modules_are_aliases(old, new, names):
    target = importlib.import_module(new)
    sys.modules.pop(old, None)
    message = rf"{re.escape(old)} is deprecated.*use {re.escape(new)}"
    with pytest.warns(DeprecationWarning, match=message):
        shim = importlib.import_module(old)
    for name in names:
        assert getattr(shim, name) is getattr(target, name)
    assert shim.__all__ == names


def test_transport_reexports_batch_repot(no_warnings):
    import potmap.transport as transport
    from potmap.models import repot

    assert transport.RePOT is repot.RePOT
    assert "RePOT" in transport.__all__


def test_bhm_package_reexports_the_estimator(no_warnings):
    import potmap.models as models
    from potmap.models.bhm import SINGLE_SCALE, BayesianHilbertMap, PlacedKernels, estimator, placed

    assert BayesianHilbertMap is estimator.BayesianHilbertMap is models.BayesianHilbertMap
    assert SINGLE_SCALE is estimator.SINGLE_SCALE
    assert PlacedKernels is placed.PlacedKernels


#: the deprecation aliases of renamed modules: potmap itself never imports one
DEPRECATED_MODULES = {"potmap.models.abhm.tiles", "potmap.models.bhm_full",
                      "potmap.models.bhm_files", "potmap.models.placed_kernels",
                      "potmap.models.bhm_kernel_map", "potmap.transport.repot",
                      "potmap.transport.mapping", "potmap.evaluation.pipeline",
                      "potmap.evaluation.transfer"}


def test_potmap_imports_no_deprecated_module():
    spec = importlib.util.spec_from_file_location(
        "_import_graph", Path(__file__).resolve().parents[1] / "tools" / "import_graph.py")
    ig = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ig)
    graph = ig.module_graph()
    assert DEPRECATED_MODULES <= set(graph)  # each alias is still there, for one release
    users = sorted((a, b) for a, deps in graph.items() for b in deps
                   if b in DEPRECATED_MODULES and a not in DEPRECATED_MODULES)
    assert not users, f"potmap imports its own deprecated modules: {users}"


def test_the_doctest_run_skips_every_deprecated_module():
    # ``pytest --doctest-modules src`` would import the aliases and print their warnings
    src = Path(__file__).resolve().parents[1] / "src"
    spec = importlib.util.spec_from_file_location("_src_conftest", src / "conftest.py")
    conf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conf)
    skipped = {p.removesuffix(".py").replace("/", ".") for p in conf.collect_ignore}
    assert skipped == DEPRECATED_MODULES
    assert all((src / p).is_file() for p in conf.collect_ignore)


def test_the_transfer_module_moved_and_the_function_stays():
    """``potmap.transport.transfer`` is the function; the module of that name is ``pot``, its
    old path an alias that warns (and leaves the function in place)."""
    import potmap.transport as transport
    from potmap.transport import pot, target

    with pytest.warns(DeprecationWarning, match=r"potmap\.transport\.transfer is deprecated.*"
                                                r"potmap\.transport\.pot"):
        from potmap.transport.transfer import ParameterTransport
    assert ParameterTransport is pot.ParameterTransport
    assert transport.transfer is target.transfer and callable(transport.transfer)
    with pytest.warns(DeprecationWarning, match=r"repot_online\.transfer is deprecated"):
        from potmap.transport.repot_online import transfer
    assert transfer is target.transfer


def test_distributed_torch_threads_is_n_threads(no_warnings):
    from potmap.mapping.distributed import distributed_transfer

    with pytest.warns(DeprecationWarning, match=r"torch_threads=\) is deprecated.*n_threads="):
        with pytest.raises(ValidationError, match="n_threads must be >= 1"):
            distributed_transfer([], None, scheduler="sync", torch_threads=0)
