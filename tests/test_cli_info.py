"""``potmap --version``, ``potmap info`` on every file kind, ``experiment --help``, the
default export resolution, the evaluate bar and ``--json`` params."""

import dataclasses
import json
from importlib.metadata import version

import numpy as np
import pytest
from typer.testing import CliRunner

import potmap
from potmap import api, cli
from potmap.cli import app
from potmap.data.raster import default_resolution, readable_step
from potmap.errors import FileFormatError
from potmap.experiments import EXPERIMENTS
from potmap.io.atomic import load_npz, save_npz
from potmap.transport import AtomDictionary, CouplingConfig

runner = CliRunner()


def _info(path) -> dict:
    r = runner.invoke(app, ["info", str(path)])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_version():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0
    assert r.stdout.strip() == f"potmap {version('potmap')}"
    assert potmap.__version__ in r.stdout


def test_info_on_an_atom_dictionary(town_transfer, tmp_path):
    atoms, _ = town_transfer
    path = atoms.save(tmp_path / "atoms.npz")
    d = _info(path)
    assert d == json.loads(json.dumps(api.describe(atoms))) == json.loads(
        json.dumps(atoms.summary()))                     # the CLI prints the API's summary
    assert d["kind"] == "atom-dictionary" and d["version"] == 1
    assert d["n_atoms"] == len(atoms) == len(d["atoms"])
    assert d["n_kernels"] == atoms.n_kernels == sum(a["n_kernels"] for a in d["atoms"])
    assert d["n_hits"] == sum(len(a.hits) for a in atoms)
    assert d["n_free"] == sum(len(a.free) for a in atoms)
    for a, atom in zip(d["atoms"], atoms.atoms, strict=True):
        assert (a["n_hits"], a["n_free"], a["n_kernels"]) == (len(atom.hits), len(atom.free),
                                                             atom.n_kernels)
        assert a["n_points"] == len(atom.hits) + len(atom.free)
        assert (a["scan"], a["sector"]) == (atom.scan, atom.sector)
        ls = 1 / np.sqrt(2 * atom.gammas)
        assert a["lengthscale_m"]["min"] == pytest.approx(ls.min())
        assert a["lengthscale_m"]["median"] == pytest.approx(np.median(ls))
        assert a["lengthscale_m"]["max"] == pytest.approx(ls.max())
    # the dictionary-wide spread, over every kernel, and the coupling eps "auto" takes from it
    every = np.concatenate([1 / np.sqrt(2 * a.gammas) for a in atoms])
    assert d["lengthscale_m"] == pytest.approx(
        {"min": every.min(), "median": np.median(every), "max": every.max()})
    assert d["auto_hq_eps_m2"] == pytest.approx((d["auto_eps_factor"] * np.median(every)) ** 2)
    assert d["auto_hq_eps_m2"] == pytest.approx(CouplingConfig().eps_for(atoms)[0])


def test_info_on_an_atom_dictionary_of_another_format_version(town_transfer, tmp_path):
    atoms, _ = town_transfer
    meta, arrays = load_npz(atoms.save(tmp_path / "atoms.npz"), kind="atom-dictionary",
                            versions=(1,))
    other = save_npz(tmp_path / "v2.npz", kind="atom-dictionary", version=2, meta=meta,
                     arrays=arrays)
    with pytest.raises(FileFormatError, match=r"v2\.npz: atom-dictionary format version 2 is "
                                              r"not supported \(this potmap reads versions \[1\]\)"):
        AtomDictionary.load(other)
    r = runner.invoke(app, ["info", str(other)])
    assert r.exit_code == 2
    assert "atom-dictionary format version 2 is not supported" in r.output
    # an atom without kernels has no width spread
    a = atoms[0]
    bare = dataclasses.replace(a, hinges=np.zeros((0, 2)), gammas=np.zeros(0),
                               weight_mean=np.zeros(0), weight_var=np.zeros(0))
    s = AtomDictionary([bare]).summary()
    assert s["lengthscale_m"] is None and s["auto_hq_eps_m2"] is None
    assert s["atoms"][0]["n_kernels"] == 0 and s["atoms"][0]["lengthscale_m"] is None


def test_info_on_every_other_file_kind(tmp_path):
    scans, model = tmp_path / "s.npz", tmp_path / "m.npz"
    for args in (["simulate", "--world", "indoor", "--scans", "5", "--beams", "90",
                  "--out", str(scans)],
                 ["fit", str(scans), "--out", str(model), "--hinge-spacing", "0.5"],
                 ["export", str(model), "--format", "npz", "--out", str(tmp_path / "r.npz")],
                 ["export", str(model), "--format", "grid", "--out", str(tmp_path / "g.npz")]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
    s = _info(scans)
    assert s["kind"] == "scan-sequence" and s["n_scans"] == 5
    assert s["beams_per_scan"] == {"min": 90, "max": 90}
    m = _info(model)
    assert m["kind"] == "bhm" and m["hinge_spacing"] == 0.5 and m["n_scans"] == 5
    r = _info(tmp_path / "r.npz")
    assert r["kind"] == "occupancy-raster" and r["resolution"] == readable_step(r["resolution"])
    g = _info(tmp_path / "g.npz")
    assert g["kind"] == "occupancy-grid" and g["width"] > 0 and g["height"] > 0


def test_info_refuses_a_foreign_file(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, a=np.zeros(3))
    r = runner.invoke(app, ["info", str(p)])
    assert r.exit_code == 2 and r.output.startswith("error: ")


def test_experiment_help_lists_the_experiments():
    assert set(cli.EXPERIMENTS) == set(EXPERIMENTS)
    r = runner.invoke(app, ["experiment", "--help"])
    assert r.exit_code == 0
    for name in EXPERIMENTS:
        assert f"  {name} " in r.output


@pytest.mark.parametrize(("raw", "step"), [(0.0880795, 0.1), (0.05, 0.05), (0.0501, 0.1),
                                           (0.12, 0.2), (0.21, 0.25), (0.3, 0.5), (0.7, 1.0),
                                           (1.5, 2.0), (4.0, 5.0), (12.0, 20.0)])
def test_readable_step(raw, step):
    assert readable_step(raw) == step


def test_default_resolution_is_readable_and_under_the_cap():
    for w, h in [(100, 130), (250, 250), (37, 12), (1000, 800), (3, 3)]:
        res = default_resolution((0, 0, w, h))
        assert res == readable_step(res) and res >= 0.05
        assert (w / res) * (h / res) <= 1_500_000 * (1 + 1e-9)
    # the area that gave 0.0880795 m before rounding now gets 0.1 m
    side = 0.0880795 * np.sqrt(1_500_000)
    assert default_resolution((0, 0, side, side)) == 0.1


def test_evaluate_bar_ends_at_100_percent_and_json_params_hold_the_defaults(tmp_path):
    scans = tmp_path / "s.npz"
    r = runner.invoke(app, ["simulate", "--world", "indoor", "--scans", "30", "--beams", "90",
                            "--out", str(scans)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["evaluate", str(scans), "--model", "bhm", "--protocol", "blocks",
                            "--json"])
    assert r.exit_code == 0, r.output
    assert "100%" in r.stderr and "30/30" not in r.stderr.replace("\r", "\n").splitlines()[-1]
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["params"] == {"hinge_spacing": 0.25, "lengthscale": 0.125, "prior_var": 30.0}
    r = runner.invoke(app, ["evaluate", str(scans), "--model", "bhm", "--hinge-spacing", "0.5",
                            "--json"])
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["params"]["hinge_spacing"] == 0.5 and d["params"]["lengthscale"] == 0.25


def test_info_on_an_online_repot_file(town_transfer, tmp_path):
    from potmap.transport import OnlineRePOT

    atoms, tgt = town_transfer
    model = OnlineRePOT(atoms, hinge_spacing=1.0).fit(tgt[:3])
    d = _info(model.save(tmp_path / "repot.npz"))
    assert d["kind"] == "online-repot" and d["n_scans"] == 3 == model.n_scans_
    assert d["n_transported"] == model.n_transported_
    assert d["hinge_spacing"] == 1.0
