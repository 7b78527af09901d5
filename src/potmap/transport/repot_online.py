"""Online RePOT: the transported kernels as basis functions of a sequentially updated BHM.

RePOT, as the paper defines it, uses the transported parameters as the prior of a Bayesian
Hilbert map whose weights are then updated with the sequential variational (Jaakkola-Jordan)
update. :class:`OnlineRePOT` does exactly that, one scan at a time, with no batch refit:

1. **Transport.** The scan is transported by :class:`~potmap.transport.pot.
   ParameterTransport` (POT, calibrated by its sector's match, ``calibrate="self"``); scans
   that see only space earlier transports covered are not transported (keyframes,
   ``keyframe_novelty``, :mod:`potmap.transport.keyframes`).
2. **Placing the kernels** (``projection="kernels"``, the default). The kernels POT placed,
   with their transported positions and widths, become basis functions of the target map
   beside BHM's own lattices (:meth:`BayesianHilbertMap.add_kernels`): each with the prior
   ``N(transported mean, var_scale x transported variance)`` (floored at ``min_var``, not
   clipped to the lattice's prior). The kernels of one scan are fused per cell of the
   transport's fusion cell, and a cell already held keeps its kernel: overlapping keyframes do
   not stack copies of one source kernel, and a kernel that has seen data is not reset.
   BHM's fine lattice (prior ``N(0, prior_var)``), its coarse lattice and its bias absorb what
   the transported kernels do not explain; where no transported kernel reaches, the map is
   BHM's, whose background returns to the prior away from its data.

   The lattice projections of earlier releases stay for comparison: ``"snap"`` adds each
   kernel's weight, scaled by ``gamma_lattice / gamma_kernel`` (the same mass), to its
   nearest fine-lattice node; ``"sample"`` sets each node near a transported kernel to the
   transported logit there divided by the lattice's sum of kernel values. Their prior
   variance is ``var_scale`` times the transported one, clipped to ``[min_var, prior_var]``,
   and only nodes still at the plain prior get it (:meth:`BayesianHilbertMap.set_prior`).
3. **Update.** The scan's training points are absorbed by ``BayesianHilbertMap.partial_fit``
   (the posterior after scan ``t`` is the prior of scan ``t + 1``), the placed kernels'
   weights with the lattice's, in one compiled EM.

Its time per scan is the transport (keyframes only) plus BHM's own update.

Examples
--------
>>> from potmap.sim import simulate                                           # doctest: +SKIP
>>> rep = OnlineRePOT(atoms).fit(simulate("town2", n_scans=50))               # doctest: +SKIP
>>> rep.predict_proba([[10.0, 100.0]])                                        # doctest: +SKIP
"""

from __future__ import annotations

import sys
import tempfile
import time as _time
import warnings
from pathlib import Path

import numpy as np

from .._base import ParamsMixin
from .._validation import (
    check_at_most,
    check_in,
    check_instance,
    check_labels,
    check_points,
    check_positive,
)
from ..data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN, scan_to_points
from ..data.scan import Scan
from ..errors import FileFormatError, NotFittedError, ValidationError
from ..features import gamma_to_lengthscale, rbf_features
from ..io.atomic import load_npz, read_header, save_npz
from ..models.bhm import BayesianHilbertMap
from ..models.driver import ScanStream, drive
from ..models.kernel_map import KernelMap
from ..models.predictive import ProbitPredictions
from .atoms import AtomDictionary
from .config import (
    CouplingConfig,
    HingeMapConfig,
    KeyframeConfig,
    RankingConfig,
    SectorConfig,
    TransportConfig,
)
from .pot import ParameterTransport, check_target
from .settings import resolve_config, settings_from_json, settings_to_json

__all__ = ["OnlineRePOT", "PROJECTIONS", "points_rng"]

_KIND = "online-repot"
#: 2: the coupling eps in m^2 (CouplingConfig.eps_units); version 1 files are read with the
#: relative eps they were written with
_VERSION = 2
PROJECTIONS = ("kernels", "sample", "snap")


class OnlineRePOT(ProbitPredictions, ParamsMixin):
    """Online RePOT (see the module docstring), scikit-learn conventions.

    Parameters
    ----------
    atoms : AtomDictionary
        The source dictionary (may be None for a model loaded only to predict).
    hinge_spacing, lengthscale, prior_var, scan_n_iter, area, bias
        Of the :class:`~potmap.models.bhm.BayesianHilbertMap`, with its defaults (0.25 m, half
        the spacing, 30, 3 EM iterations per scan, grown from the data, a bias): without
        transported kernels the map is BHM's, so RePOT's gain over BHM is the transport's.
    var_scale : float, default 10
        Multiplies the transported variances in the prior of the placed kernels (chosen on the
        dev logs among 1, 10 and 100: 1 costs up to 0.055 AUC with 1 of 64 beams kept, 100 up
        to 0.039 NLL at the cold start; ``docs/transport.md``).
    min_var : float, default 0.01
        Floor of the transported prior variances (a transported weight is never certain).
    projection : {"kernels", "sample", "snap"}, default "kernels"
        How the transported kernels enter the map (module docstring): as basis functions of
        their own, or projected onto the fine lattice (the earlier design, for comparison).
    min_coverage : float, default 0.1
        ``"sample"``: nodes where the transported kernels' values sum below this get no prior.
    keyframe_novelty : float or None, default 0.5
        Transport only scans with at least this fraction of their hits (within the sector
        radius) in 1 m cells no earlier transport covered (None: every scan).
    transport_params : dict, optional
        More keyword parameters of :class:`~potmap.transport.pot.ParameterTransport`
        (e.g. ``{"coupling": CouplingConfig(hq_samples=1500)}``; a config given here replaces
        this model's default config whole; saved with the model, so its values must be what
        JSON holds, configs included). Defaults that differ from the transport's own:
        ``coupling=CouplingConfig(hq_samples=400)``, ``ranking=RankingConfig(rank_keep=4)`` (a prior
        needs less precision than a map; on csail, dev, these and ``keyframe_novelty=0.5``
        cost nothing against every scan at full size: the ``every scan at full size`` row
        of ``docs/transport.md``) and ``calibrate="self"`` (on csail ``forward`` the
        uncalibrated prior cost AUC; a one-off run).
    free_density, margin : float
        Beam sampling of :meth:`partial_fit` when no points are given.
    random_state : int, default 0

    Attributes
    ----------
    bhm_ : BayesianHilbertMap, the map
    transport_ : ParameterTransport (None after :meth:`load` without atoms)
    n_scans_, n_transported_ : int
    n_primed_ : int, weights that got a transported prior (placed kernels, or lattice nodes)
    fit_ms_per_scan_ : list of float, transport + update per scan
    """

    def __init__(self, atoms: AtomDictionary | None = None, *, hinge_spacing: float = 0.25,
                 lengthscale: float | None = None, prior_var: float = 30.0, bias: bool = True,
                 scan_n_iter: int = 3, area=None, var_scale: float = 10.0,
                 min_var: float = 1e-2, projection: str = "kernels", min_coverage: float = 0.1,
                 keyframe_novelty: float | None = 0.5, transport_params: dict | None = None,
                 free_density: float = DEFAULT_FREE_DENSITY, margin: float = DEFAULT_MARGIN,
                 random_state=0) -> None:
        self.atoms = atoms
        self.hinge_spacing = hinge_spacing
        self.lengthscale = lengthscale
        self.prior_var = prior_var
        self.bias = bias
        self.scan_n_iter = scan_n_iter
        self.area = area
        self.var_scale = var_scale
        self.min_var = min_var
        self.projection = projection
        self.min_coverage = min_coverage
        self.keyframe_novelty = keyframe_novelty
        self.transport_params = transport_params
        self.free_density = free_density
        self.margin = margin
        self.random_state = random_state

    # ------------------------------------------------------------------ setup
    def _bhm_params(self) -> dict:
        return dict(hinge_spacing=self.hinge_spacing, lengthscale=self.lengthscale,
                    prior_var=self.prior_var, bias=self.bias, scan_n_iter=self.scan_n_iter,
                    area=self.area)

    def transport_settings(self) -> tuple[TransportConfig, dict]:
        """The transport's config and run keywords: ``transport_params`` over this model's
        own defaults (:meth:`own_transport`; a config given there replaces the default
        config whole, a step's config that step; flat keywords of earlier releases replace
        one field, with their warning)."""
        cfg, run = resolve_config(self.transport_params or {},
                                  TransportConfig(**self.own_transport()),
                                  func="OnlineRePOT(transport_params)", stacklevel=6)
        run.setdefault("random_state", self.random_state)
        return cfg, run

    def own_transport(self) -> dict:
        """This model's own defaults for the transport's steps."""
        return {"keyframes": KeyframeConfig(keyframe_novelty=self.keyframe_novelty),
                "coupling": CouplingConfig(hq_samples=400), "ranking": RankingConfig(rank_keep=4),
                "sectors": SectorConfig(free_density=self.free_density),
                "hinge_map": HingeMapConfig(calibrate="self")}

    def _setup(self) -> None:
        check_in("projection", self.projection, PROJECTIONS)
        self._vs = check_positive("var_scale", self.var_scale)
        self._cov_min = check_positive("min_coverage", self.min_coverage, strict=False)
        pv = check_positive("prior_var", self.prior_var)
        self._mv = check_at_most("min_var", check_positive("min_var", self.min_var),
                                 "prior_var", pv)
        bhm = BayesianHilbertMap(**self._bhm_params())
        bhm.checked_params()  # every BHM parameter checked now, not at the first scan
        self.bhm_ = bhm
        self.transport_ = None
        if self.atoms is not None:
            check_instance("atoms", self.atoms, AtomDictionary)
            if self.projection == "kernels":
                _warn_single_width(self.atoms)
            cfg, run = self.transport_settings()
            self.transport_ = ParameterTransport(self.atoms, cfg, **run).prepare()
        self._seed = int(self.random_state or 0)
        self.n_scans_ = 0
        self.n_transported_ = 0
        self.n_primed_ = 0
        self.fit_ms_per_scan_: list[float] = []

    def prepare(self) -> OnlineRePOT:
        """Reset and check every parameter now, and build the transport (its atom bank and
        self-maps), so that the first scan's time is the scan's alone."""
        self._setup()
        return self

    # ------------------------------------------------------------------ fitting
    def fit(self, scans, points=None, *, progress=None) -> OnlineRePOT:
        """Reset, then :meth:`partial_fit` every scan in order (``points``: optional list of
        ``LabelledPoints``, one per scan; default: sampled from each scan's beams;
        ``progress(done, total)`` after each scan)."""
        scans = check_target(scans)
        if points is not None and len(points) != len(scans):
            raise ValidationError(f"points must have one entry per scan ({len(scans)}), got "
                                  f"{len(points)}")
        self._setup()
        drive(self, ScanStream(scans, points), progress=progress)
        return self

    def partial_fit(self, scan: Scan, X=None, y=None, *, scan_index: int | None = None
                    ) -> OnlineRePOT:
        """Transport one scan and absorb its training points ``X, y`` (default: sampled from
        the scan's beams): transport, projection, one sequential BHM update."""
        if not hasattr(self, "bhm_"):
            self._setup()
        if not isinstance(scan, Scan):
            raise ValidationError(f"partial_fit needs a Scan, got {type(scan).__name__}")
        if self.transport_ is None:
            raise ValidationError("this OnlineRePOT has no atoms (loaded without atoms=); "
                                  "pass atoms= to load, or use absorb(kernels, X, y)")
        t0 = _time.perf_counter()
        idx = self.n_scans_ if scan_index is None else int(scan_index)
        if X is None:
            pts = scan_to_points(scan, free_density=self.free_density, margin=self.margin,
                                 scan_index=idx, random_state=points_rng(self._seed, idx))
            X, y = pts.X, pts.y
        self.transport_.partial_fit(scan, idx)
        self.n_transported_ = self.transport_.n_transported_
        self._absorb(self.transport_.last_scan_map_, X, y)
        self.fit_ms_per_scan_.append((_time.perf_counter() - t0) * 1e3)
        return self

    def absorb(self, kernels: KernelMap, X, y, *, fusion_cell: float | None = None
               ) -> OnlineRePOT:
        """Absorb one scan whose transported kernels were computed elsewhere (e.g. on a Dask
        worker, :mod:`potmap.mapping.distributed`): projection, then the sequential update.
        ``fusion_cell``: the cell of that transport's fusion (``ParameterTransport.
        fusion_cell_``), in which the placed kernels are fused too (default: this model's
        own transport's, else its hinge spacing)."""
        if not hasattr(self, "bhm_"):
            self._setup()
        if not isinstance(kernels, KernelMap):
            raise ValidationError(f"kernels must be a KernelMap, got {type(kernels).__name__}")
        if fusion_cell is not None:
            self._cell = check_positive("fusion_cell", fusion_cell)
        t0 = _time.perf_counter()
        self._absorb(kernels, X, y)
        self.fit_ms_per_scan_.append((_time.perf_counter() - t0) * 1e3)
        return self

    def _absorb(self, km: KernelMap, X, y) -> None:
        X = check_points("X", X, allow_empty=True)
        y = check_labels("y", y, X.shape[0])
        self.n_primed_ += self._prime(km, X)
        if X.shape[0]:
            self.bhm_.partial_fit(X, y)
        self.n_scans_ += 1

    def _prime(self, km: KernelMap, X: np.ndarray) -> int:
        """Project one scan's transported kernels onto the lattice as prior (see module)."""
        if len(km) == 0:
            return 0
        bhm = self.bhm_
        if self.projection == "kernels":
            cell = (self.transport_.fusion_cell_ if self.transport_ is not None
                    else getattr(self, "_cell", float(bhm.hinge_spacing)))
            var = np.maximum(self._vs * km.weight_var, self._mv)
            return bhm.add_kernels(km.hinges, km.gammas, km.weight_mean, var, cell=cell)
        if not hasattr(bhm, "grid_"):
            # initialise the lattice on this scan's data and kernels (a plain-prior node:
            # set_prior leaves it at the prior, so it stays free for the projection below)
            P = np.vstack([km.hinges, X]) if X.shape[0] else km.hinges
            bhm.set_prior(P[:1], [0.0], [self.prior_var])
        g = bhm.grid_
        s, o = g.spacing, np.asarray(g.origin)
        ij = np.rint((km.hinges - o) / s).astype(np.int64)
        if self.projection == "snap":
            node, inv = np.unique(ij, axis=0, return_inverse=True)
            inv = inv.reshape(-1)
            mass = km.weight_mean * (g.gamma / km.gammas)
            mean = np.bincount(inv, mass, minlength=len(node))
            var = np.bincount(inv, km.weight_var, minlength=len(node)) / np.bincount(inv)
        else:
            r = int(np.clip(np.ceil(2.0 * np.median(gamma_to_lengthscale(km.gammas)) / s), 1, 3))
            off = np.array([(a, b) for a in range(-r, r + 1) for b in range(-r, r + 1)])
            node = np.unique((ij[:, None, :] + off[None]).reshape(-1, 2), axis=0)
            F = rbf_features(o + node * s, km.hinges, km.gammas, cutoff=km.cutoff,
                             tree=km._get_tree())
            cover = np.asarray(F.sum(1)).reshape(-1)
            keep = cover >= max(self._cov_min, 1e-12)
            node, F, cover = node[keep], F[keep], cover[keep]
            k1 = np.exp(-g.gamma * s * s * np.arange(-4, 5) ** 2).sum()
            mean = (F @ km.weight_mean) / (k1 * k1)
            var = (F @ km.weight_var) / cover
        var = np.clip(self._vs * var, self._mv, self.prior_var)
        return bhm.set_prior(o + node * s, mean, var)

    # ------------------------------------------------------------------ prediction
    def _check_fitted(self) -> None:
        if not hasattr(self, "bhm_"):
            raise NotFittedError("this OnlineRePOT is not fitted yet; call fit or partial_fit")

    def predict_logit(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the occupancy logit at ``X`` (mean 0 and the prior's
        variance, P = 0.5 with a wide spread, where the map has absorbed nothing yet)."""
        self._check_fitted()
        X = check_points("X", X)
        if not hasattr(self.bhm_, "mean_"):
            return np.zeros(X.shape[0]), np.full(X.shape[0], float(self.bhm_.prior_var))
        return self.bhm_.predict_logit(X)

    def to_kernel_map(self) -> KernelMap:
        """The map as a :class:`KernelMap`: the lattice weights with data or a transported
        prior as kernels, the untouched hinges as unbounded lattices (the same predictions as
        the map, far from its data too)."""
        self._check_fitted()
        if not hasattr(self.bhm_, "mean_"):
            z = np.zeros(0)
            return KernelMap(np.zeros((0, 2)), z, z, z).with_background()
        return self.bhm_.to_kernel_map(untouched="lattice")

    @property
    def kernel_map_(self) -> KernelMap:
        return self.to_kernel_map()

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write a versioned npz (no pickle): the parameters (without the atoms) and the
        BHM's own file, embedded. The atoms are not saved: give them to :meth:`load`."""
        self._check_fitted()
        if not hasattr(self.bhm_, "mean_"):
            raise NotFittedError("this OnlineRePOT has absorbed no data yet; nothing to save")
        params = {k: v for k, v in self.get_params().items()
                  if k not in ("atoms", "transport_params")}
        if params["area"] is not None:
            params["area"] = [float(a) for a in params["area"]]
        tp = settings_to_json(self.transport_params or {})
        with tempfile.TemporaryDirectory() as d:
            blob = np.frombuffer(self.bhm_.save(Path(d) / "bhm.npz").read_bytes(), np.uint8)
        meta = {"params": params, "transport_params": tp, "n_scans": int(self.n_scans_),
                "n_transported": int(self.n_transported_), "n_primed": int(self.n_primed_)}
        return save_npz(path, kind=_KIND, version=_VERSION, meta=meta, arrays={"bhm": blob})

    @classmethod
    def load(cls, path: str | Path, atoms: AtomDictionary | None = None) -> OnlineRePOT:
        """Read a file written by :meth:`save`; with ``atoms`` it can go on transporting
        (its keyframe coverage starts afresh)."""
        meta, arr = load_npz(path, kind=_KIND, versions=(1, _VERSION))
        try:
            params = dict(meta["params"])
            model = cls(atoms, **params)
            # flat keywords of older files replace one field of this model's own defaults;
            # version 1 files ran the coupling at eps relative to each problem's largest cost
            tp = settings_from_json(meta["transport_params"] or {}, base=model.own_transport(),
                                    legacy_eps=read_header(path).get("version") == 1)
            model.transport_params = tp or None
            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "bhm.npz"
                p.write_bytes(np.asarray(arr["bhm"], dtype=np.uint8).tobytes())
                bhm = BayesianHilbertMap.load(p)
            counts = (int(meta["n_scans"]), int(meta["n_transported"]), int(meta["n_primed"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(f"{path}: online-repot file has a bad entry {exc}") from None
        model._setup()
        model.bhm_ = bhm
        model.n_scans_, model.n_transported_, model.n_primed_ = counts
        return model


def _warn_single_width(atoms: AtomDictionary) -> None:
    """RePOT places the transported kernels with their widths: atoms whose kernels all have
    one width (BHM sources) carry no geometry beyond their weights."""
    g = np.concatenate([a.gammas for a in atoms]) if len(atoms) else np.zeros(0)
    if g.size > 1 and float(g.max()) <= float(g.min()) * (1 + 1e-9):
        warnings.warn(
            f"every kernel of these atoms has one width (lengthscale "
            f"{float(gamma_to_lengthscale(g[:1])[0]):.3g} m, e.g. atoms built from BHM "
            "sources): RePOT then transports weights but no geometry; build the atoms from "
            "ABHM sources (potmap atoms build --source-model abhm, the default)", UserWarning,
            stacklevel=4)


#: the second word of every online RePOT scan's seed: ``default_rng([seed, 31, scan])``
_POINTS_STREAM = 31


def points_rng(seed: int, scan_index: int) -> np.random.Generator:
    """The generator of RePOT's training points of scan ``scan_index`` when none are given:
    the same in every transfer of seed ``seed``, whatever ran before (serial or on Dask).

    Examples
    --------
    >>> float(points_rng(0, 3).random()) == float(points_rng(0, 3).random())
    True
    """
    return np.random.default_rng([int(seed), _POINTS_STREAM, int(scan_index)])


def __getattr__(name: str):
    # transfer() moved to potmap.transport.target (re-exported as potmap.transport.transfer)
    if name == "transfer":
        warnings.warn("potmap.transport.repot_online.transfer is deprecated and will be removed "
                      "in the next release; use potmap.transport.transfer", DeprecationWarning,
                      stacklevel=2)
        return sys.modules[__package__].transfer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
