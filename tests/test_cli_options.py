"""Every command checks its options before it reads any data: exit status 2, one error line."""

import pytest
from typer.testing import CliRunner

import potmap.api as api
from potmap.cli import app

runner = CliRunner()

#: what a command does once its options are checked: each is made to fail the test if called
WORK = ["load_dataset", "load_atoms", "load_model_file", "run_experiment", "run_demo",
        "simulate_to_file", "plot_world_file", "convert_dataset", "export_file",
        "plot_model_file", "describe_file", "transfer_dataset", "build_atom_dictionary",
        "fit_dataset"]

D = "data.npz"
CASES = [
    (["fit", D, "--out", "o.npz", "--hinge-spacing", "-1"], "hinge_spacing must be > 0"),
    (["fit", D, "--out", "o.npz", "--model", "foo"], "model must be one of"),
    (["fit", D, "--out", "o.npz", "--free-range", "-3"], "free_range must be >= 0"),
    (["fit", D, "--out", "o.npz", "--free-density", "-1"], "free_density must be > 0"),
    (["fit", D, "--out", "o.npz", "--prior-var", "0"], "prior_var must be > 0"),
    (["fit", D, "--out", "o.npz", "--lengthscale", "0"], "lengthscale must be > 0"),
    (["fit", D, "--out", "o.npz", "--model", "abhm", "--prior-var", "1"],
     "--model abhm does not take --prior-var"),
    (["fit", D, "--out", "o.npz", "--format", "foo"], "format must be one of carmen"),
    (["evaluate", D, "--model", "foo"], "model must be one of"),
    (["evaluate", D, "--hinge-spacing", "-1"], "hinge_spacing must be > 0"),
    (["evaluate", D, "--model", "octomap", "--resolution", "-1"], "resolution must be > 0"),
    (["evaluate", D, "--model", "pot"], "needs atoms"),
    (["evaluate", D, "--model", "octomap", "--hinge-spacing", "0.5"],
     "--model octomap does not take --hinge-spacing (octomap's options: resolution,"),
    (["evaluate", D, "--model", "knn", "--resolution", "0.1", "--prior-var", "2"],
     "--model knn does not take --prior-var, --resolution (knn's options: n_neighbors, clip; "
     "on the command line: none)"),
    (["evaluate", D, "--protocol", "foo"], "protocol must be one of"),
    (["evaluate", D, "--protocol", "beams", "--horizon", "3"], "horizon applies to protocol"),
    (["atoms", "build", D, "--out", "a.npz", "--source-model", "foo"], "source_model"),
    (["atoms", "build", D, "--out", "a.npz", "--n-atoms", "0"], "n_atoms must be >= 1"),
    (["transfer", D, "--atoms", D, "--out", "t.npz", "--workers", "0"], "workers must be >= 1"),
    (["transfer", D, "--atoms", D, "--out", "t.npz", "--batch-size", "0"], "batch_size"),
    (["transfer", D, "--atoms", D, "--out", "t.npz", "--scheduler", "foo"], "scheduler must"),
    (["transfer", D, "--atoms", D, "--out", "t.npz", "--refine", "batch", "--fill-spacing", "-1"],
     "fill_spacing must be > 0"),
    (["transfer", D, "--atoms", D, "--out", "t.npz", "--tile-size", "-1"], "tile_size"),
    (["export", D, "--out", "e", "--format", "foo"], "format must be one of ('pgm'"),
    (["export", D, "--out", "e", "--mode", "foo"], "mode must be one of"),
    (["export", D, "--out", "e", "--resolution", "-1"], "resolution must be > 0"),
    (["export", D, "--out", "e", "--std-threshold", "-1"], "std_threshold must be >= 0"),
    (["export", D, "--out", "e", "--area", "0", "0", "-1", "5"], "area must have xmax > xmin"),
    (["plot", D, "--out", "p.png", "--resolution", "0"], "resolution must be > 0"),
    (["convert", D, "--out", "c.mcap", "--storage", "foo"], "storage must be one of"),
    (["simulate", "--world", "foo", "--out", "s.npz"], "world must be one of"),
    (["simulate", "--scans", "0", "--out", "s.npz"], "n_scans must be >= 1"),
    (["experiment", "foo"], "experiment must be one of"),
]


@pytest.fixture
def no_work(monkeypatch):
    def called(*args, **kwargs):
        raise AssertionError("a command did work before its options were checked")

    for name in WORK:
        monkeypatch.setattr(api, name, called)


@pytest.mark.parametrize(("args", "message"), CASES, ids=[" ".join(c[0][:1] + c[0][2:])
                                                          for c in CASES])
def test_bad_option_exits_2_before_any_data_is_read(no_work, tmp_path, monkeypatch, args,
                                                     message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / D).write_bytes(b"")
    r = runner.invoke(app, args)
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 2, r.output
    lines = r.output.splitlines()
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith("error: "), r.output   # on its own line
    assert message in errors[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [D]                 # nothing written


def test_format_error_lists_only_real_choices(no_work, tmp_path):
    r = runner.invoke(app, ["fit", str(tmp_path / D), "--out", str(tmp_path / "o.npz"),
                            "--format", "foo"])
    assert r.exit_code == 2
    assert "None" not in r.output and "rosbag" in r.output and "'foo'" in r.output
