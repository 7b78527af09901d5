"""ParameterTransport's configuration objects: one frozen dataclass per step, the flat
keywords of earlier releases still working (with a warning) and giving the same maps, nested
get_params / set_params, errors that name ``config.field``, JSON; and ``Atom.scale_m`` (the
50 m normaliser, ``length_scale`` before)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from potmap.errors import ValidationError
from potmap.io.atomic import load_npz, save_npz
from potmap.transport import (
    AggregatorConfig,
    AtomDictionary,
    CouplingConfig,
    HingeMapConfig,
    KeyframeConfig,
    OnlineRePOT,
    ParameterTransport,
    RankingConfig,
    SectorConfig,
    build_atoms,
)
from potmap.transport.atoms import Atom
from potmap.transport.settings import (
    changed_settings,
    fold_flat,
    settings_from_json,
    settings_to_json,
)

#: a small transport in the old spelling, and the same in the new one
FLAT = dict(n_rotations=3, rank_hits=60, rank_free=20, rank_keep=4, hq_samples=150,
            hq_tol=1e-3, hq_free_samples=60, oos_points="all", anchor_radius=2.0,
            delta=0.4, keyframe_cell=2.0)
CONFIGS = dict(ranking=RankingConfig(n_rotations=3, rank_hits=60, rank_free=20, rank_keep=4),
               coupling=CouplingConfig(hq_samples=150, hq_tol=1e-3, hq_free_samples=60),
               hinge_map=HingeMapConfig(oos_points="all", anchor_radius=2.0),
               aggregator=AggregatorConfig(delta=0.4), keyframes=KeyframeConfig(keyframe_cell=2.0))


@pytest.fixture()
def no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def _arrays(km):
    return {"hinges": km.hinges, "gammas": km.gammas, "weight_mean": km.weight_mean,
            "weight_var": km.weight_var, **{f"extra.{k}": v for k, v in km.extra.items()}}


def test_flat_keywords_warn_and_give_identical_maps(town_transfer):
    atoms, tgt = town_transfer
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new = ParameterTransport(atoms, random_state=4, sectors=SectorConfig(n_sectors=4), **CONFIGS).fit(tgt[:3])
    with pytest.warns(DeprecationWarning) as rec:
        old = ParameterTransport(atoms, random_state=4, sectors=SectorConfig(n_sectors=4), **FLAT)
    msg = str(rec[0].message)
    assert "ParameterTransport(n_rotations=" in msg and "next release" in msg
    for spelled in ("ranking=RankingConfig(rank_keep=...)", "coupling=CouplingConfig(hq_tol=...)",
                    "hinge_map=HingeMapConfig(anchor_radius=...)",
                    "aggregator=AggregatorConfig(delta=...)",
                    "keyframes=KeyframeConfig(keyframe_cell=...)"):
        assert spelled in msg
    assert old.get_params(deep=False) == new.get_params(deep=False)
    old.fit(tgt[:3])
    a, b = _arrays(old.kernel_map_), _arrays(new.kernel_map_)
    assert a.keys() == b.keys() and len(new.kernel_map_) > 0
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert old.choices_ == new.choices_
    # the settings differ from the defaults: the same map would be a vacuous comparison
    default = ParameterTransport(atoms, random_state=4, sectors=SectorConfig(n_sectors=4)).fit(tgt[:3]).kernel_map_
    assert len(default) != len(new.kernel_map_) or not np.array_equal(default.hinges,
                                                                       new.kernel_map_.hinges)


def test_flat_keywords_conflicts_unknown_and_attributes():
    with pytest.raises(ValidationError, match=r"rank_keep= is the deprecated spelling of "
                                              r"ranking\.rank_keep; give it once"):
        ParameterTransport(None, ranking=RankingConfig(rank_keep=3), rank_keep=5)
    with pytest.warns(DeprecationWarning):   # the same value both ways is not a conflict
        pt = ParameterTransport(None, ranking=RankingConfig(rank_keep=3, tol=1e-2), rank_keep=3,
                                rank_eps=1e-2)
    assert (pt.ranking.rank_keep, pt.ranking.tol, pt.ranking.rank_eps) == (3, 1e-2, 1e-2)
    with pytest.raises(TypeError, match="unexpected keyword argument 'rank_kep'"):
        ParameterTransport(None, rank_kep=3)
    # the flat attributes of earlier releases read through, with the warning
    with pytest.warns(DeprecationWarning, match=r"ParameterTransport\.rank_keep .*\.ranking\."
                                                r"rank_keep"):
        assert pt.rank_keep == 3
    with pytest.raises(AttributeError, match="no_such"):
        _ = pt.no_such


def test_get_params_set_params_nested(no_warnings):
    pt = ParameterTransport(None, coupling=CouplingConfig(hq_samples=400),
                            sectors=SectorConfig(n_sectors=4))
    shallow = pt.get_params(deep=False)
    assert list(shallow) == ["atoms", "config", "n_jobs", "n_threads", "random_state"]
    assert shallow["config"].coupling.hq_samples == 400 and pt.sectors.n_sectors == 4
    deep = pt.get_params()
    assert deep["config__coupling__hq_samples"] == 400
    assert deep["config__ranking__rank_eps"] == 5e-3
    assert ParameterTransport(**shallow).get_params() == deep       # clone
    cfg = pt.coupling
    # a step's fields by the step's name, or by their full path
    pt.set_params(coupling__hq_eps=1e-3, ranking__rank_keep=None,
                  config__sectors__n_sectors=6)
    assert pt.coupling == dataclasses.replace(cfg, hq_eps=1e-3) and cfg.hq_eps == "auto"
    assert pt.ranking.rank_keep is None and pt.sectors.n_sectors == 6
    # a whole config and one of its fields: the field wins (scikit-learn's order)
    pt.set_params(**{"hinge_map": HingeMapConfig(oos_map="knn"), "hinge_map__anchor_radius": 3.0})
    assert pt.hinge_map == HingeMapConfig(oos_map="knn", anchor_radius=3.0)
    before = pt.get_params(deep=False)
    pt.set_params(**before)                                         # a round trip changes nothing
    assert pt.get_params() == {**deep, **pt.get_params()} and pt.get_params(deep=False) == before
    with pytest.raises(ValidationError, match="ranking allows: n_rotations"):
        pt.set_params(ranking__rank_kep=1)
    with pytest.raises(ValidationError, match="'n_jobs' is not a configuration"):
        pt.set_params(n_jobs__x=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        pt.ranking.rank_keep = 2  # type: ignore[misc]


@pytest.mark.parametrize(("kw", "message"), [
    (dict(ranking=RankingConfig(rank_eps=-1)), r"ranking\.rank_eps must be > 0, got -1"),
    (dict(ranking=RankingConfig(rank_keep=0)), r"ranking\.rank_keep must be >= 1, got 0"),
    (dict(ranking=RankingConfig(rank_dtype=torch.int8)),
     r"ranking\.rank_dtype must be one of torch\.float32, torch\.float64 .*got torch\.int8"),
    (dict(coupling=CouplingConfig(hq_free_eps="x")),
     r"coupling\.hq_free_eps must be 'auto' or a finite number > 0 \(squared metres.*got 'x'"),
    (dict(coupling=CouplingConfig(hq_max_iter=1.5)),
     r"coupling\.hq_max_iter must be an integer, got 1\.5"),
    (dict(hinge_map=HingeMapConfig(oos_map="nearest")),
     r"hinge_map\.oos_map must be one of \('ferradans', 'knn'\), got 'nearest'"),
    (dict(aggregator=AggregatorConfig(aggregation="mean")),
     r"aggregator\.aggregation must be one of \('fuse', 'concat'\), got 'mean'"),
    (dict(aggregator=AggregatorConfig(window=0)), r"aggregator\.window must be >= 1, got 0"),
    (dict(keyframes=KeyframeConfig(keyframe_novelty=1.5)),
     r"keyframes\.keyframe_novelty must be in \[0, 1\], got 1\.5"),
    (dict(ranking={"rank_eps": 1e-3}), r"ranking must be a RankingConfig, got dict"),
    (dict(hinge_map=HingeMapConfig(calibrate="platt")),
     r"hinge_map\.calibrate must be one of .*got 'platt'"),
    (dict(sectors=SectorConfig(n_sectors=0)), r"sectors\.n_sectors must be >= 1, got 0"),
    (dict(config={"ranking": RankingConfig()}), r"config must be a TransportConfig, got dict"),
])
def test_bad_settings_name_the_field_value_and_what_is_allowed(town_transfer, kw, message):
    atoms, tgt = town_transfer
    with pytest.raises(ValidationError, match=message):
        ParameterTransport(atoms, **kw).fit(tgt[:1])


def test_configs_to_json_and_back(no_warnings):
    params = {**CONFIGS, "ranking": RankingConfig(rank_dtype=torch.float64),
              "hinge_map": HingeMapConfig(calibrate="self"), "sectors": SectorConfig(n_sectors=4),
              "n_jobs": 2}
    js = settings_to_json(params)
    assert js["ranking"]["rank_dtype"] == "float64" and js["coupling"]["dtype"] == "float64"
    import json

    assert settings_from_json(json.loads(json.dumps(js))) == params
    with pytest.raises(ValidationError, match="cannot be saved as JSON"):
        settings_to_json({"n_jobs": object()})
    with pytest.raises(ValidationError, match=r"unknown ranking settings \['x'\]"):
        RankingConfig.from_dict({"x": 1})
    # what files written before the configs hold: flat names, read without a warning
    assert settings_from_json({"hq_samples": 900, "calibrate": "walls", "n_sectors": 4}) == {
        "coupling": CouplingConfig(hq_samples=900), "hinge_map": HingeMapConfig(calibrate="walls"),
        "sectors": SectorConfig(n_sectors=4)}
    # what a run record names: the settings that differ from the defaults, by flat name
    assert changed_settings({**CONFIGS, "n_sectors": 5}, {"n_sectors": 5}) == {
        "n_rotations": 3, "rank_hits": 60, "rank_free": 20, "rank_keep": 4, "hq_samples": 150,
        "hq_tol": 1e-3, "hq_free_samples": 60, "anchor_radius": 2.0, "delta": 0.4,
        "keyframe_cell": 2.0}
    assert fold_flat("f", {}, FLAT, warn=False) == CONFIGS


def test_online_repot_transport_params(town_transfer, tmp_path):
    atoms, tgt = town_transfer
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # these are BHM atoms (one kernel width): that warning is not what this test is about
        warnings.filterwarnings("ignore", message="every kernel of these atoms")
        new = OnlineRePOT(atoms, transport_params={"coupling": CouplingConfig(hq_samples=1500),
                                                   "sectors": SectorConfig(n_sectors=4)})
        new.fit(tgt[:2])
    # its own defaults for the transport, and a config given replaces one whole
    tp = new.transport_.config
    assert tp.coupling == CouplingConfig() and tp.ranking == RankingConfig(rank_keep=4)
    assert tp.keyframes == KeyframeConfig(keyframe_novelty=0.5)
    assert tp.hinge_map.calibrate == "self" and tp.sectors.n_sectors == 4
    # the old flat spelling replaces the one field of the model's default, with the warning
    with pytest.warns(DeprecationWarning, match=r"OnlineRePOT\(transport_params\)\(hq_samples=\)"):
        old = OnlineRePOT(atoms, transport_params={"hq_samples": 1500,
                                                   "sectors": SectorConfig(n_sectors=4)})
        old.fit(tgt[:2])
    assert old.transport_.get_params() == new.transport_.get_params()
    np.testing.assert_array_equal(old.to_kernel_map().weight_mean,
                                  new.to_kernel_map().weight_mean)
    # saved as JSON, loaded back as configs
    path = new.save(tmp_path / "rep.npz")
    meta, _ = load_npz(path, kind="online-repot", versions=(2,))
    assert meta["transport_params"]["coupling"]["hq_samples"] == 1500
    back = OnlineRePOT.load(path, atoms)
    assert back.transport_params == new.transport_params
    assert back.transport_.get_params() == new.transport_.get_params()
    # a file of an earlier release holds flat keywords: they replace one field of the model's
    # own defaults (rank_keep 4, its keyframes), not of the class defaults
    meta["transport_params"] = {"rank_eps": 1e-2, "keyframe_cell": 2.0}
    meta["params"]["keyframe_novelty"] = 0.5
    old_path = tmp_path / "old.npz"
    save_npz(old_path, kind="online-repot", version=1, meta=meta,
             arrays={"bhm": load_npz(path, kind="online-repot", versions=(2,))[1]["bhm"]})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message="every kernel of these atoms")
        old_back = OnlineRePOT.load(old_path, atoms)
    tp = old_back.transport_.config
    assert tp.ranking == RankingConfig(rank_keep=4, rank_eps=1e-2)
    assert tp.keyframes == KeyframeConfig(keyframe_novelty=0.5, keyframe_cell=2.0)
    # ... and its coupling keeps the relative eps it ran with (version 1)
    assert tp.coupling == CouplingConfig(hq_samples=400, hq_eps=2e-3, eps_units="max-cost")


# ---------------------------------------------------------------------------- Atom.scale_m


def _atom(**kw):
    return Atom(np.zeros((3, 2)), np.ones((2, 2)), np.zeros((1, 2)), [2.0], [1.0], [0.5],
                [0, 0], 0.0, 50.0, 20.0, (0.0, 1.0), [0, 0, 0], "demo", 0, 0, **kw)


def test_scale_m_and_the_old_name(no_warnings):
    a = _atom()
    d = AtomDictionary([a])
    assert a.scale_m == 50.0 and d.scale_m == 50.0
    with pytest.warns(DeprecationWarning, match=r"Atom\.length_scale is deprecated.*scale_m"):
        assert a.length_scale == 50.0
    with pytest.warns(DeprecationWarning, match=r"AtomDictionary\.length_scale .*scale_m"):
        assert d.length_scale == 50.0
    from potmap.transport import atoms as atoms_module

    with pytest.warns(DeprecationWarning, match="DEFAULT_SCALE_M"):
        assert atoms_module.DEFAULT_LENGTH_SCALE == atoms_module.DEFAULT_SCALE_M == 50.0
    with pytest.raises(AttributeError):
        _ = atoms_module.DEFAULT_NO_SUCH


def test_scale_m_keyword_and_old_keyword_give_the_same_atoms(town_transfer):
    _, tgt = town_transfer
    from potmap.sim import simulate

    src = simulate("town1", n_scans=6, n_beams=90, seed=0)
    kw = dict(n_atoms=2, source_model="bhm", hinge_spacing=2.0, fit_window=2)
    new = build_atoms([src], scale_m=25.0, **kw)
    with pytest.warns(DeprecationWarning, match=r"build_atoms\(length_scale=\).*use scale_m="):
        old = build_atoms([src], length_scale=25.0, **kw)
    assert new.scale_m == old.scale_m == 25.0 and new.params["scale_m"] == 25.0
    for x, y in zip(old, new, strict=True):
        np.testing.assert_array_equal(x.hinges, y.hinges)
        np.testing.assert_array_equal(x.hits, y.hits)
    # world hinges do not depend on the normaliser
    ref = build_atoms([src], **kw)
    np.testing.assert_allclose(ref[0].world_hinges(), new[0].world_hinges(), atol=1e-9)
    with pytest.raises(ValidationError, match="give scale_m= only"):
        build_atoms([src], scale_m=20.0, length_scale=25.0, **kw)
    with pytest.warns(DeprecationWarning, match=r"Atom\.from_scan\(length_scale=\)"):
        a = Atom.from_scan(tgt[0], 0, None, length_scale=10.0)
    assert a.scale_m == 10.0


def test_atom_file_written_the_old_way_still_loads(tmp_path, no_warnings):
    """Before the rename, ``build_atoms`` recorded ``length_scale`` in the file's params; the
    arrays are unchanged (the normaliser is column 1 of ``scalars``)."""
    d = AtomDictionary([_atom(), _atom()], params={"length_scale": 50.0, "n_sectors": 5})
    path = d.save(tmp_path / "new.npz")
    meta, arrays = load_npz(path, kind="atom-dictionary", versions=(1,))
    assert meta["params"] == {"length_scale": 50.0, "n_sectors": 5}
    scalars = arrays["scalars"].copy()
    scalars[:, 1] = 40.0   # an old file with another normaliser
    old = save_npz(tmp_path / "old.npz", kind="atom-dictionary", version=1, meta=meta,
                   arrays={**arrays, "scalars": scalars})
    back = AtomDictionary.load(old)
    assert back.scale_m == 40.0 and [a.scale_m for a in back] == [40.0, 40.0]
    assert back.params["length_scale"] == 50.0   # what the file says, as it says it


def test_flat_attribute_writes_set_the_config_field(town_transfer):
    atoms, _ = town_transfer
    pt = ParameterTransport(atoms)
    with pytest.warns(DeprecationWarning, match=r"set_params\(ranking__rank_eps=\.\.\.\)"):
        pt.rank_eps = 0.05
    assert pt.ranking.rank_eps == 0.05 and "rank_eps" not in pt.__dict__


def test_distributed_names_a_config_of_the_wrong_type(town_transfer):
    from potmap.mapping.distributed import distributed_transfer

    atoms, tgt = town_transfer
    with pytest.raises(ValidationError, match="ranking must be a RankingConfig, got dict"):
        distributed_transfer(list(tgt)[:1], atoms, scheduler="sync", ranking={"rank_keep": 4})


def test_numpy_scalars_in_a_config_save_as_json():
    import json

    from potmap.transport.settings import settings_from_json, settings_to_json

    text = json.dumps(settings_to_json({"ranking": RankingConfig(rank_keep=np.int64(4))}))
    assert settings_from_json(json.loads(text))["ranking"] == RankingConfig(rank_keep=4)
