"""The model registry: what :func:`~potmap.evaluation.runner.evaluate`, ``fit``, ``describe``,
:func:`~potmap.models.load_model` and the command line know of each model, said once.

A model is registered with :func:`register_model` (potmap's own in
:mod:`potmap.evaluation.builtin_models`; yours from your own code):

>>> from potmap.evaluation.registry import register_model, unregister_model
>>> class Half:
...     def __init__(self, *, p: float = 0.5):
...         self.p = p
...     def partial_fit(self, X, y):
...         return self
...     def predict_proba(self, X):
...         import numpy as np
...         return np.tile([1 - self.p, self.p], (len(X), 1))
>>> spec = register_model("half", Half, input="points", help="a coin")
>>> spec.option_names()
('p',)
>>> unregister_model("half")

``evaluate(data, "half")`` then feeds it each training scan's labelled points
(``partial_fit(X, y)``) and scores ``predict_proba`` at every checkpoint; ``potmap evaluate
--model half`` does the same (in a process that registered it). An option a model does not
take (``params={"q": 1}``) is a :class:`~potmap.errors.ValidationError` naming the option, the
model and the options it takes, before any work.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from .._validation import check_in
from ..errors import ValidationError
from ..models import model_files

__all__ = ["ModelSpec", "INPUTS", "register_model", "unregister_model", "model_spec",
           "model_names", "model_options", "check_model_params", "make_model",
           "describe_model", "signature_options", "fit_scan_by_scan"]

#: what a model is fed: labelled points, scans, or scans and an atom dictionary
INPUTS = ("points", "scans", "atoms")


@dataclass(frozen=True)
class ModelSpec:
    """One registered model (see :func:`register_model` for what each field means)."""

    name: str
    factory: Callable[..., Any]
    input: str = "points"
    sequential: bool = True
    file_kinds: tuple[str, ...] = ()
    load: Callable[[Any], Any] | None = None
    options: Sequence[str] | Callable[[], Sequence[str]] | None = None
    seeded: bool = False
    area: bool = False
    warm_up: Callable[[], Any] | None = None
    fit: bool | Callable[..., Any] = False
    run: Callable[..., Any] | None = None
    describe: Callable[[Any], dict] | None = None
    types: Callable[[], tuple[type, ...]] | None = None
    used_params: Callable[[dict], dict] | None = None
    help: str = ""

    @property
    def needs_atoms(self) -> bool:
        """Whether it is built from an atom dictionary (``evaluate(..., atoms=)``)."""
        return self.input == "atoms"

    @property
    def needs_scans(self) -> bool:
        """Whether it needs scans (poses and beams), not only labelled points."""
        return self.input in ("scans", "atoms")

    @property
    def fittable(self) -> bool:
        """Whether ``potmap fit`` (:func:`potmap.api.fit_dataset`) fits it."""
        return self.fit is not False and self.fit is not None

    def option_names(self) -> tuple[str, ...]:
        """The keyword parameters it takes (``params`` of evaluate and fit), in order."""
        opts = self.options() if callable(self.options) else self.options
        if opts is None:
            opts = signature_options(self.factory, skip=("random_state",) if self.seeded else ())
        return tuple(opts)

    def model_types(self) -> tuple[type, ...]:
        """The classes of its fitted models (what :func:`describe_model` matches)."""
        if self.types is not None:
            return tuple(self.types())
        return (self.factory,) if inspect.isclass(self.factory) else ()

    def fit_data(self, data, params: dict, *, free_density=None, free_range=None,
                 random_state=0, progress=None, live=None):
        """Fit it on a whole dataset (what ``potmap fit`` does); see :func:`register_model`."""
        if not self.fittable:
            raise ValidationError(f"model {self.name!r} is not fitted by fit; fit takes "
                                  f"{', '.join(model_names(fittable=True))}")
        kw = {"free_density": free_density, "free_range": free_range,
              "random_state": random_state, "progress": progress, "live": live}
        if self.fit is True:
            return fit_scan_by_scan(self, data, params, **kw)
        return self.fit(data, params, **kw)


_SPECS: dict[str, ModelSpec] = {}
#: the file kinds each registration added to load_model's table (removed with it)
_ADDED_KINDS: dict[str, tuple[str, ...]] = {}


def signature_options(f: Callable, *, skip: Sequence[str] = ()) -> tuple[str, ...]:
    """The keyword parameters of ``f`` (a class: of its constructor) that have a default or are
    keyword-only, less ``skip``; required positional ones (``atoms``) are not options.

    Examples
    --------
    >>> def f(atoms, *, a=1, b=2, random_state=None): ...
    >>> signature_options(f, skip=("random_state",))
    ('a', 'b')
    """
    P = inspect.Parameter
    out = []
    for p in inspect.signature(f).parameters.values():
        if p.kind in (P.VAR_POSITIONAL, P.VAR_KEYWORD, P.POSITIONAL_ONLY) or p.name in skip:
            continue
        if p.kind is P.POSITIONAL_OR_KEYWORD and p.default is P.empty:
            continue
        out.append(p.name)
    return tuple(out)


def _takes_var_keyword(f: Callable) -> bool:
    try:
        params = inspect.signature(f).parameters.values()
    except (TypeError, ValueError):
        return True
    return any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def register_model(name: str, factory: Callable[..., Any], *, input: str = "points",
                   sequential: bool = True, file_kinds: Sequence[str] = (),
                   load: Callable[[Any], Any] | None = None,
                   options: Sequence[str] | Callable[[], Sequence[str]] | None = None,
                   seeded: bool = False, area: bool = False,
                   warm_up: Callable[[], Any] | None = None,
                   fit: bool | Callable[..., Any] = False, run: Callable[..., Any] | None = None,
                   describe: Callable[[Any], dict] | None = None,
                   types: Callable[[], tuple[type, ...]] | None = None,
                   used_params: Callable[[dict], dict] | None = None, help: str = "",
                   replace: bool = False) -> ModelSpec:
    """Register a model under ``name`` for evaluate, fit, describe, load_model and the CLI.

    Parameters
    ----------
    name : str
        What ``evaluate(data, name)`` and ``--model NAME`` call it.
    factory : callable
        ``factory(**params)`` returns a fresh, unfitted model; a class is a factory. An
        ``"atoms"`` model's factory is ``factory(atoms, **params)``.
    input : {"points", "scans", "atoms"}
        What evaluate feeds it. ``"points"``: each training scan's labelled points,
        ``partial_fit(X, y)`` (sequential) or, at every checkpoint, ``fit(X, y)`` on all of them
        (``fit(X, y, groups=scan_ids)`` where ``fit`` takes ``groups``); ``"scans"``: each
        training scan, ``partial_fit(scan)`` (with ``scan_index=``, its index in the data,
        where it takes one; ``partial_fit(scan, X, y)`` gets the scan's training points too);
        ``"atoms"``: built from an atom dictionary (needs ``run``). A sequential model is fed
        by :func:`potmap.models.driver.drive`, in the form its ``partial_fit`` asks for. Every
        model predicts with ``predict_proba(X)[:, 1]``.
    sequential : bool
        True: it absorbs the training stream once, in order, and is scored at each checkpoint;
        False: it is built and fitted afresh at every checkpoint (a batch model).
    file_kinds : sequence of str
        The kinds of the files its models save (``__format__`` header).
    load : callable, optional
        ``load(path)`` reads those kinds: :func:`potmap.models.load_model` (``potmap info``,
        ``plot``, ``export``) then reads them too.
    options : sequence of str or callable, optional
        The keyword parameters it takes (a callable returning them, to import late). Default:
        the factory's (its constructor's) keyword parameters; a factory taking ``**kwargs``
        must say them.
    seeded : bool
        Evaluate and fit give it ``random_state`` (the split's ``seed``, fit's
        ``random_state``); ``random_state`` is then not one of its options.
    area : bool
        Evaluate and fit set its ``area`` to the data's extent when it has none (BHM).
    warm_up : callable, optional
        Called once before a timed evaluation (a compiled kernel's JIT, say).
    fit : bool or callable
        How ``potmap fit`` fits it: False, not at all; True, scan by scan
        (:func:`fit_scan_by_scan`, for sequential points and scans models); a callable
        ``fit(data, params, *, free_density, free_range, random_state, progress, live)``
        returning the fitted model.
    run : callable, optional
        How evaluate runs it, instead of by ``input``: ``run(plan, params, *, seed, progress,
        atoms)`` returning a :class:`~potmap.evaluation.runs.Run`.
    describe : callable, optional
        ``describe(model) -> dict``: what ``potmap info`` prints for its fitted models.
    types : callable, optional
        ``types() -> tuple of classes``: the classes ``describe`` is for (default: the
        factory, when it is a class).
    used_params : callable, optional
        ``used_params(params) -> dict``: the parameters a run will use, checked, with its
        defaults filled in (``potmap evaluate --json`` records them).
    help : str
        A few words after its name in ``--model``'s help (``"the floor"``).
    replace : bool
        Replace a model registered under ``name`` (else that is an error).

    Returns
    -------
    ModelSpec
    """
    if not isinstance(name, str) or not name or name != name.strip() or " " in name:
        raise ValidationError(f"name must be a non-empty string without spaces, got {name!r}")
    if name in _SPECS and not replace:
        raise ValidationError(f"model {name!r} is registered already; pass replace=True to "
                              "replace it")
    if not callable(factory):
        raise ValidationError(f"factory must be callable (factory(**params) -> model), got "
                              f"{factory!r}")
    check_in("input", input, INPUTS)
    if run is None and input == "atoms":
        raise ValidationError(f"model {name!r}: an 'atoms' model needs run= (how evaluate "
                              "runs it)")
    if run is None and input == "scans" and not sequential:
        raise ValidationError(f"model {name!r}: a batch model (sequential=False) takes input="
                              "'points', or needs run=")
    if fit is True and (input == "atoms" or not sequential):
        raise ValidationError(f"model {name!r}: fit=True fits a sequential 'points' or "
                              "'scans' model scan by scan; give fit= a function for this one")
    if fit is not True and fit is not False and fit is not None and not callable(fit):
        raise ValidationError(f"fit must be True, False or a function, got {fit!r}")
    if options is None and _takes_var_keyword(factory):
        raise ValidationError(f"model {name!r}: its factory takes **kwargs, so say its "
                              "options= (the keyword parameters it takes)")
    if isinstance(options, str):
        raise ValidationError(f"options must be a sequence of names, got the string {options!r}")
    kinds = (file_kinds,) if isinstance(file_kinds, str) else tuple(file_kinds)
    if load is not None and not callable(load):
        raise ValidationError(f"load must be callable (load(path) -> model), got {load!r}")
    if name in _SPECS:
        unregister_model(name)
    added: list[str] = []
    if load is not None:
        have = set(model_files.file_kinds())
        try:  # a kind another loader reads is refused
            for kind in kinds:
                model_files.register_file_kind(kind, load)
                if kind not in have:
                    added.append(kind)
        except ValidationError:
            for kind in added:
                model_files.unregister_file_kind(kind)
            raise
    spec = ModelSpec(name, factory, input, bool(sequential), kinds, load,
                     tuple(options) if options is not None and not callable(options)
                     else options, bool(seeded), bool(area), warm_up, fit, run, describe,
                     types, used_params, str(help))
    _SPECS[name] = spec
    _ADDED_KINDS[name] = tuple(added)
    return spec


def unregister_model(name: str) -> None:
    """Remove the model registered under ``name`` (and the file kinds its registration made
    :func:`~potmap.models.load_model` read)."""
    model_spec(name)
    del _SPECS[name]
    for kind in _ADDED_KINDS.pop(name, ()):
        model_files.unregister_file_kind(kind)


def model_names(*, fittable: bool = False) -> tuple[str, ...]:
    """The registered models' names, in registration order (``fittable``: only those that
    ``potmap fit`` fits)."""
    return tuple(n for n, s in _SPECS.items() if s.fittable or not fittable)


def model_spec(name: str) -> ModelSpec:
    """The registration of ``name`` (a ValidationError listing the names if there is none)."""
    check_in("model", name, model_names())
    return _SPECS[name]


def model_options(name: str) -> tuple[str, ...]:
    """The keyword parameters model ``name`` takes."""
    return model_spec(name).option_names()


def check_model_params(name: str, params: dict | None) -> dict:
    """``params`` as a new dict, if model ``name`` takes every one of them.

    Examples
    --------
    >>> check_model_params("knn", {"hinge_spacing": 0.5})
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: hinge_spacing is not an option of model 'knn'; knn takes n_neighbors, clip
    """
    params = dict(params or {})
    takes = model_options(name)
    bad = [k for k in params if k not in takes]
    if bad:
        these = ", ".join(map(str, bad))
        verb = "is not an option" if len(bad) == 1 else "are not options"
        raise ValidationError(f"{these} {verb} of model {name!r}; {name} takes "
                              f"{', '.join(takes) if takes else 'no options'}")
    return params


def make_model(name: str, **params):
    """A fresh, unfitted model by name, with keyword parameters (checked against its
    options). Models built from atoms (``pot``, ``repot``, ...) are built by
    ``evaluate(..., atoms=)``.

    Examples
    --------
    >>> make_model("knn", n_neighbors=3).n_neighbors
    3
    """
    spec = model_spec(name)
    if spec.needs_atoms:
        raise ValidationError(f"model {name!r} is built from atoms: use evaluate(..., atoms=...)")
    return spec.factory(**check_model_params(name, params))


def describe_model(model) -> dict | None:
    """What ``potmap info`` prints for a fitted model of a registered kind (None if no
    registration describes it)."""
    for spec in _SPECS.values():
        if spec.describe is not None:
            types = spec.model_types()
            if types and isinstance(model, types):
                return spec.describe(model)
    return None


def fit_scan_by_scan(spec: ModelSpec, data, params: dict, *, free_density=None,
                     free_range=None, random_state=0, progress=None, live=None):
    """Fit ``spec``'s model on a whole dataset, scan by scan, with
    :func:`potmap.models.pipeline.map_scans` (``fit=True``): scans are sampled into labelled
    points (or fed as they are to a ``"scans"`` model); labelled points go one scan id at a
    time. ``live`` (a :class:`~potmap.export.foxglove_live.LiveMap`) shows it growing."""
    from ..data.points import LabelledPoints
    from ..data.scan import ScanSequence
    from ..models.pipeline import map_scans

    est = spec.factory(**params, **({"random_state": random_state} if spec.seeded else {}))
    if isinstance(data, ScanSequence):
        if len(data) == 0:
            raise ValidationError("the dataset has no scans")
        if spec.area and est.area is None:
            est.area = data.bounds()
        kw = {"free_density": free_density, "free_range": free_range,
              "random_state": random_state}
    elif isinstance(data, LabelledPoints):
        if len(data) == 0:
            raise ValidationError("the dataset has no points")
        if spec.area and est.area is None:
            est.area = (*data.X.min(0), *data.X.max(0))
        kw = {}
    else:
        raise ValidationError(
            f"data must be scans or labelled points, got {type(data).__name__}")
    if live is not None and isinstance(data, ScanSequence):
        progress = live.scan_hook(est, data, progress)
    return map_scans(est, data, progress=progress, **kw)
