"""The model registry: one registration per model, read by evaluate, fit, describe, load_model
and the command line (whose option routing cannot hand a model an option it does not take)."""

from __future__ import annotations

import inspect
import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import potmap.api as api
from potmap.cli import app
from potmap.errors import FileFormatError, ValidationError
from potmap.evaluation import runner as evaluation_runner
from potmap.evaluation.registry import (
    check_model_params,
    describe_model,
    make_model,
    model_names,
    model_options,
    model_spec,
    register_model,
    unregister_model,
)
from potmap.io import save_scans
from potmap.io.atomic import save_npz
from potmap.models import load_model
from potmap.sim import simulate

runner = CliRunner()
BUILTIN = ("knn", "bhm", "octomap", "abhm", "pot", "repot", "repot-batch")


class ConstantModel:
    """A toy points model: every point is occupied with probability ``p``, whatever it saw."""

    def __init__(self, *, p: float = 0.5) -> None:
        self.p = p
        self.n_points_ = 0
        self.n_calls_ = 0

    def partial_fit(self, X, y):
        self.n_points_ += len(y)
        self.n_calls_ += 1
        return self

    def predict_proba(self, X):
        return np.tile([1.0 - self.p, self.p], (len(X), 1))

    def save(self, path):
        return save_npz(path, kind="toy-constant", version=1, meta={"p": self.p}, arrays={})

    @classmethod
    def load(cls, path):
        from potmap.io.atomic import load_npz

        meta, _ = load_npz(path, kind="toy-constant", versions=(1,))
        return cls(p=meta["p"])


class OccupiedFraction:
    """A toy batch model: refitted at every checkpoint, it predicts the occupied fraction of
    the training points it was given."""

    def __init__(self, *, random_state=None) -> None:
        self.random_state = random_state

    def fit(self, X, y):
        self.p_ = float(np.mean(y))
        self.n_ = len(y)
        return self

    def predict_proba(self, X):
        return np.tile([1.0 - self.p_, self.p_], (len(X), 1))


@pytest.fixture
def toy():
    spec = register_model("const", ConstantModel, input="points", fit=True,
                          file_kinds=("toy-constant",), load=ConstantModel.load,
                          describe=lambda m: {"kind": "toy-constant", "p": m.p},
                          help="a toy")
    yield spec
    unregister_model("const")


@pytest.fixture(scope="module")
def seq():
    return simulate("indoor", n_scans=8, seed=2, n_beams=60)


def _carmen_log(path, seq) -> None:
    """``seq`` as a CARMEN log (FLASER lines, no-return beams at the maximum range)."""
    lines = []
    for i, s in enumerate(seq.scans):
        r = np.where(s.returned, s.ranges, s.max_range)
        x, y, th = s.pose
        lines.append(f"FLASER {len(r)} {' '.join(f'{v:.3f}' for v in r)} "
                     f"{x} {y} {th} {x} {y} {th} {i * 0.1} h {i * 0.1}")
    path.write_text("\n".join(lines) + "\n")


def _model_help(command: str) -> list[str]:
    """The model names ``potmap COMMAND --help`` lists for ``--model``."""
    r = runner.invoke(app, [command, "--help"], terminal_width=100)
    assert r.exit_code == 0, r.output
    text = re.sub(r"(\w)- (\w)", r"\1-\2", " ".join(r.output.split()))  # unwrap repot-batch
    listed = re.search(r"--model <str> model: (.*?) \[default: bhm\]", text).group(1)
    listed = re.sub(r" \([^)]*\)", "", listed)
    return re.split(r", | or ", listed)


# -- the registry holds potmap's own models --------------------------------------------------
def test_the_builtin_models_are_registered_once_in_order():
    assert model_names()[:len(BUILTIN)] == BUILTIN
    assert evaluation_runner.MODELS == BUILTIN == api.MODELS
    assert evaluation_runner.SEQUENTIAL == ("knn", "bhm", "octomap", "pot", "repot")
    assert model_names(fittable=True) == ("bhm", "abhm")
    assert [n for n in BUILTIN if model_spec(n).needs_atoms] == ["pot", "repot", "repot-batch"]
    assert [n for n in BUILTIN if model_spec(n).needs_scans] == \
        ["octomap", "pot", "repot", "repot-batch"]
    assert model_spec("abhm").file_kinds == ("abhm", "abhm-tiled")


def test_options_come_from_the_estimators_signatures():
    from potmap.models import BayesianHilbertMap, OctoMapBaseline
    from potmap.models.knn import KNNVote

    for name, cls in (("knn", KNNVote), ("bhm", BayesianHilbertMap),
                      ("octomap", OctoMapBaseline)):
        assert model_options(name) == tuple(inspect.signature(cls).parameters)
    abhm = model_options("abhm")
    assert "hinge_spacing" in abhm and "region_size" in abhm and "random_state" not in abhm
    pot = model_options("pot")
    assert {"ranking", "delta", "random_state", "repot_params"} <= set(pot)
    assert "atoms" not in pot and "hinge_spacing" not in pot


def test_an_option_the_model_does_not_take_is_named_with_what_it_takes(seq):
    with pytest.raises(ValidationError) as e:
        api.evaluate(seq, "octomap", params={"hinge_spacing": 0.5}, measure_query=False)
    msg = str(e.value)
    assert msg.startswith("hinge_spacing is not an option of model 'octomap'; octomap takes ")
    assert "resolution, max_range" in msg
    with pytest.raises(ValidationError, match="lengthscale, prior_var are not options of "
                                              "model 'knn'; knn takes n_neighbors, clip"):
        check_model_params("knn", {"lengthscale": 1.0, "prior_var": 2.0, "clip": 0.1})
    with pytest.raises(ValidationError, match="is not an option of model 'bhm'"):
        api.fit_dataset(seq, "bhm", params={"resolution": 0.1})
    with pytest.raises(ValidationError, match="model must be one of"):
        make_model("no-such-model")
    assert make_model("octomap", resolution=0.2).resolution == 0.2


def test_the_octomap_option_that_used_to_end_in_a_traceback(seq, tmp_path):
    log = tmp_path / "tiny.log"
    _carmen_log(log, seq)
    r = runner.invoke(app, ["evaluate", str(log), "--model", "octomap", "--hinge-spacing",
                            "0.5"])
    assert r.exit_code == 2 and isinstance(r.exception, SystemExit), r.output
    errors = [line for line in r.output.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in r.output
    assert errors[0].startswith("error: --model octomap does not take --hinge-spacing "
                                "(octomap's options: resolution,")
    assert errors[0].endswith("on the command line: --resolution)")
    r = runner.invoke(app, ["evaluate", str(log), "--model", "octomap", "--resolution", "0.2",
                            "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["params"] == {"resolution": 0.2}


def test_fit_routes_the_flags_a_model_takes(seq, tmp_path, monkeypatch):
    data = save_scans(tmp_path / "s.npz", seq)
    seen = {}

    class Saved:
        def save(self, out):
            return out

    def fit_dataset(ds, model, *, params, **kw):
        seen[model] = params
        return Saved()

    monkeypatch.setattr(api, "fit_dataset", fit_dataset)
    r = runner.invoke(app, ["fit", str(data), "--model", "abhm", "--hinge-spacing", "2",
                            "--out", str(tmp_path / "m.npz")])
    assert r.exit_code == 0, r.output
    assert seen == {"abhm": {"hinge_spacing": 2.0}}   # ABHM takes hinge_spacing: passed on


# -- a model registered from user code -------------------------------------------------------
def test_a_registered_model_is_evaluated_like_the_others(toy, seq):
    assert "const" in model_names() and model_options("const") == ("p",)
    r = api.evaluate(seq, "const", protocol="forward", horizon=2, at=[2, 4], seed=1,
                     params={"p": 0.7}, measure_query=False)
    assert r.model == "const" and r.params == {"p": 0.7} and r.n_checkpoints == 2
    knn = api.evaluate(seq, "knn", protocol="forward", horizon=2, at=[2, 4], seed=1,
                       measure_query=False)
    assert (r.n_train, r.n_test, r.n_test_occupied) == (knn.n_train, knn.n_test,
                                                        knn.n_test_occupied)  # same split
    frac = r.n_test_occupied / r.n_test
    nll = -(frac * np.log(0.7) + (1 - frac) * np.log(0.3))
    assert r.auc == 0.5 and r.nll == pytest.approx(nll, rel=1e-6)
    assert isinstance(r.estimator, ConstantModel) and r.estimator.n_points_ == r.n_train
    with pytest.raises(ValidationError, match="q is not an option of model 'const'; const "
                                              "takes p"):
        api.evaluate(seq, "const", params={"q": 1})


def test_a_registered_batch_model_is_refitted_at_every_checkpoint(seq):
    register_model("occupied-fraction", OccupiedFraction, input="points", sequential=False,
                   seeded=True)
    try:
        assert model_options("occupied-fraction") == ()   # random_state is the runner's
        r = api.evaluate(seq, "occupied-fraction", protocol="forward", horizon=2,
                         at=[1, 3, 5], seed=3, measure_query=False)
    finally:
        unregister_model("occupied-fraction")
    assert r.n_fits == 3 and r.estimator.random_state == 3
    assert r.estimator.n_ == r.n_train                    # the last fit saw every point
    assert "occupied-fraction" not in model_names()


def test_the_cli_evaluates_a_model_registered_in_process(toy, seq, tmp_path):
    data = save_scans(tmp_path / "s.npz", seq)
    r = runner.invoke(app, ["evaluate", str(data), "--model", "const", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["model"] == "const" and d["auc"] == 0.5 and d["n_test"] > 0
    r = runner.invoke(app, ["evaluate", str(data), "--model", "const", "--lengthscale", "1"])
    assert r.exit_code == 2
    assert "error: --model const does not take --lengthscale (const's options: p; on the " \
           "command line: none)" in r.output
    assert "const (a toy)" in " ".join(runner.invoke(app, ["evaluate", "--help"]).output.split())


def test_fit_describe_and_load_model_read_the_registration(toy, seq, tmp_path):
    m = api.fit_dataset(seq, "const", params={"p": 0.25})
    assert isinstance(m, ConstantModel) and m.n_calls_ == len(seq) and m.p == 0.25
    path = m.save(tmp_path / "c.npz")
    assert load_model(path).p == 0.25
    assert api.describe(m) == describe_model(m) == {"kind": "toy-constant", "p": 0.25}
    assert api.describe_file(path) == {"kind": "toy-constant", "p": 0.25}
    unregister_model("const")
    try:
        with pytest.raises(FileFormatError, match="a potmap 'toy-constant' file, not a potmap "
                                                  "model file"):
            load_model(path)
    finally:
        register_model("const", ConstantModel, input="points")  # for the fixture's teardown


def test_registration_is_checked():
    with pytest.raises(ValidationError, match="registered already"):
        register_model("bhm", ConstantModel)
    with pytest.raises(ValidationError, match="needs run="):
        register_model("toy-atoms", ConstantModel, input="atoms")
    with pytest.raises(ValidationError, match="input must be one of"):
        register_model("toy", ConstantModel, input="pixels")
    with pytest.raises(ValidationError, match=r"\*\*kwargs, so say its options="):
        register_model("toy", lambda **kw: ConstantModel(**kw))
    with pytest.raises(ValidationError, match="file kind 'bhm' is read by"):
        register_model("toy", ConstantModel, file_kinds=("bhm",), load=ConstantModel.load)
    assert "toy" not in model_names() and "toy-atoms" not in model_names()
    assert load_model.__module__ == "potmap.models.model_files"


# -- the command line's --model is the registry ----------------------------------------------
def test_cli_model_choices_are_the_registry_names(toy):
    assert _model_help("evaluate") == list(model_names())
    assert _model_help("fit") == list(model_names(fittable=True))
    assert "const" in model_names(fittable=True)
    r = runner.invoke(app, ["evaluate", "missing.npz", "--model", "nope"])
    assert r.exit_code == 2 and str(model_names()) in r.output.replace("\n", "")


def test_cli_model_help_is_unchanged_for_the_builtin_models():
    assert _model_help("evaluate") == list(BUILTIN)
    r = runner.invoke(app, ["evaluate", "--help"], terminal_width=100)
    assert ("model: knn (the floor), bhm, octomap, abhm, pot, repot (online) or repot-batch"
            in " ".join(r.output.split()))


def test_the_adding_a_model_example_of_the_docs_runs():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    section = doc[doc.index("## Adding a model"):]
    code = section[section.index("```python\n") + 10:section.index("```\n", 10)]
    scope: dict = {}
    try:
        exec(compile(code, "architecture.md", "exec"), scope)
        assert scope["r"].model == "constant" and scope["r"].n_checkpoints == 2
        assert model_options("constant") == ("p",) and "constant" in model_names(fittable=True)
        with pytest.raises(ValidationError, match="q is not an option of model 'constant'"):
            api.evaluate(simulate("indoor", n_scans=5, seed=0), "constant", params={"q": 1})
    finally:
        if "constant" in model_names():
            unregister_model("constant")
