"""Fitting ABHM by regions (tiles with a border) and joining the tiles into one kernel map.

The authors fitted large CARLA maps in parts. :class:`TiledABHM` does it systematically: the
data's bounding box is cut into square tiles of ``region_size``; each tile is fitted on the
points of the tile grown by ``border`` on every side, and keeps only the kernels whose hinge
falls inside the tile itself (tiles on the outside edge also keep the hinges beyond the box).
"Whose hinge" means the hinge's prior centre, its initial position: hinges on the occupied points
start at the same cell centroids in neighbouring tiles, so exactly one copy of each is kept even
when the fitted copies drift across the border (ownership by fitted positions dropped both copies
or kept both, and made visible seams). Because every kept kernel was fitted with all the data within ``border`` of its
tile, and the kernels of the border are replaced by the neighbouring tile's own, the joined map
has no seams where ``border`` exceeds a few kernel radii. All tiles share one fixed bias (the
log-odds of all the data by default), so the joined map has one bias too. With an estimator
whose ``posterior.background`` is set, one background BHM is fitted on all the data first; every tile
corrects it, and its kernels lead the joined map (``tile`` -1), its bias added to the shared one.

The result is a :class:`~potmap.models.kernel_map.KernelMap` (the type that parameter transport
consumes and produces) with per-kernel metadata ``tile``, ``hinge_scale``, ``log_gamma_loc``
and ``log_gamma_scale``.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from pathlib import Path

import numpy as np

from ..._base import ParamsMixin
from ..._validation import (
    check_in,
    check_int,
    check_labels,
    check_points,
    check_positive,
    check_random_state,
)
from ...data.lattice import lattices_from_file, lattices_to_file
from ...errors import ConvergenceWarning, FileFormatError, NotFittedError, ValidationError
from ...features import extent_of
from ...io.atomic import load_npz, save_npz
from ..kernel_map import KernelMap
from ..predictive import proba_columns, probability_mean_std, probit_probability
from .background import fit_background
from .config import FLAT, fold_flat, params_from_json
from .estimator import AutomorphingHilbertMap
from .prediction import mc_predict

__all__ = ["TiledABHM", "fit_abhm_scans"]

log = logging.getLogger(__name__)

_KIND = "abhm-tiled"
#: 2: the background's untouched lattice hinges as ``lattices`` (version 1 files, whose
#: background has them as kernels or which have none, still load)
_VERSION = 2
_TILE_PARAMS = ("region_size", "border", "bias", "min_points", "random_state")


class TiledABHM(ParamsMixin):
    """ABHM fitted tile by tile, joined into one :class:`KernelMap` without seams.

    Parameters
    ----------
    estimator : AutomorphingHilbertMap, optional
        Template whose parameters every tile uses (default ``AutomorphingHilbertMap()``); it is
        not modified. Its ``posterior.bias`` and ``random_state`` are replaced per tile.
    region_size : float, default 40.0
        Side of a square tile in metres.
    border : float, default 5.0
        Extra data (m) around each tile used to fit it; should exceed the largest kernel
        radius (``cutoff * lengthscale``) by a margin.
    bias : "shared", float or False, default "shared"
        ``"shared"``: the tile with the most points learns the bias, and every other tile is
        fitted with that bias fixed; a float: that fixed bias everywhere; False: no bias.
        Over a background (the estimator's ``posterior.background`` set) ``"shared"`` is the
        background's bias alone: the tiles learn none of their own (a second bias, learned on
        one tile, shifted the logit of every unseen place and cost NLL on held-out scans of
        the dev logs, ``docs/defaults.md``).
    min_points : int, default 20
        Tiles with fewer points (tile plus border) are skipped.
    random_state : None or int
        Seeds the per-tile seeds.

    Attributes
    ----------
    kernel_map_ : KernelMap, the joined map
    tiles_ : list of dict, per fitted tile: ``box``, ``n_points``, ``n_kernels``, ``n_iter``,
        ``converged``, ``fit_time``
    bias_, bias_var_ : float, the joined map's bias and its variance: the shared bias plus the
        background's (0 without either)
    fit_time_ : float, seconds

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(0, 8, (1500, 2)); y = (X[:, 0] > 4).astype(int)
    >>> from potmap.models.abhm import ObjectiveConfig
    >>> est = AutomorphingHilbertMap(objective=ObjectiveConfig(n_steps=40))
    >>> t = TiledABHM(est, region_size=4.0, border=1.5, random_state=0).fit(X, y)
    >>> len(t.tiles_), bool(t.predict_proba([[6.0, 2.0]])[0, 1] > 0.8)
    (4, True)
    """

    def __init__(self, estimator: AutomorphingHilbertMap | None = None, *,
                 region_size: float = 40.0, border: float = 5.0, bias="shared",
                 min_points: int = 20, random_state=None) -> None:
        self.estimator = estimator
        self.region_size = region_size
        self.border = border
        self.bias = bias
        self.min_points = min_points
        self.random_state = random_state



    def _template(self) -> AutomorphingHilbertMap:
        if self.estimator is None:
            return AutomorphingHilbertMap()
        if not isinstance(self.estimator, AutomorphingHilbertMap):
            raise ValidationError(
                f"estimator must be an AutomorphingHilbertMap, got {type(self.estimator).__name__}")
        return self.estimator

    def _bias_mode(self):
        """``"shared"``, a float (fixed) or False (none)."""
        b = self.bias
        if b is False or b is None:
            return False
        if isinstance(b, str):
            return check_in("bias", b, ("shared",))
        if b is True:
            raise ValidationError("bias=True (a learned bias per tile) would make seams; use "
                                  "'shared', a number or False")
        try:
            v = float(b)
        except (TypeError, ValueError):
            raise ValidationError(f"bias must be 'shared', a number or False, got {b!r}") from None
        if not math.isfinite(v):
            raise ValidationError(f"bias must be finite, got {b!r}")
        return v

    # ------------------------------------------------------------------ fitting
    def tile_boxes(self, X) -> tuple[np.ndarray, tuple[int, int], np.ndarray]:
        """``(boxes (T, 4), (nx, ny), origin)`` of the tiles covering ``X``'s bounding box."""
        X = check_points("X", X, allow_empty=False)
        size = check_positive("region_size", self.region_size)
        lo, hi = X.min(0), X.max(0)
        nx = max(1, int(math.ceil((hi[0] - lo[0]) / size - 1e-9)))
        ny = max(1, int(math.ceil((hi[1] - lo[1]) / size - 1e-9)))
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        i, j = i.ravel(), j.ravel()
        boxes = np.column_stack([lo[0] + i * size, lo[1] + j * size,
                                 lo[0] + (i + 1) * size, lo[1] + (j + 1) * size])
        return boxes, (nx, ny), lo

    def fit(self, X, y, *, groups=None, callback=None, on_region=None) -> TiledABHM:
        """Fit every tile and join the kept kernels.

        ``groups`` (n,), optional: the scan each point came from; the background BHM then
        absorbs one scan per ``partial_fit`` (:func:`~potmap.models.abhm.background.chunks`).
        ``callback(done, total)`` (optional) is called after each tile, e.g. for a progress bar.
        ``on_region(done, total, kernel_map)`` (optional) is called after each fitted tile
        with the map joined so far (the tiles done, as the final map joins them), e.g. to
        show the map growing region by region (``potmap fit --model abhm --live``).
        One-class tiles (all free, say) are fitted too: the shared bias carries the rest.
        """
        X = check_points("X", X, allow_empty=False)
        y = check_labels("y", y, X.shape[0])
        if y.min() == y.max():
            cls = "occupied (1)" if y[0] == 1 else "free (0)"
            raise ValidationError(f"y has one class only (all {cls}); ABHM needs both "
                                  "occupied and free points")
        border = check_positive("border", self.border, strict=False)
        min_points = check_int("min_points", self.min_points, minimum=1)
        template = self._template()
        bias = self._bias_mode()
        size = check_positive("region_size", self.region_size)
        boxes, (nx, ny), origin = self.tile_boxes(X)
        rng = check_random_state(self.random_state)
        seeds = rng.integers(2 ** 31, size=boxes.shape[0])
        selections = [((X[:, 0] >= b[0] - border) & (X[:, 0] <= b[2] + border)
                       & (X[:, 1] >= b[1] - border) & (X[:, 1] <= b[3] + border))
                      for b in boxes]
        counts = np.array([int(m.sum()) for m in selections])
        order = list(range(boxes.shape[0]))
        bias_var = 0.0
        if bias == "shared":
            # the most populated tile learns the bias; every other tile uses it, fixed
            pilot = int(np.argmax(counts))
            order.remove(pilot)
            order.insert(0, pilot)
        t0 = time.perf_counter()
        checked = template._validated()  # every setting of the estimator, before any work
        bg_kind, cutoff = checked["background"], checked["cutoff"]
        background = None if bg_kind is None else fit_background(
            X, y.astype(np.float64), bg_kind, cutoff, groups)
        if background is not None and bias == "shared":
            bias, order = False, list(range(boxes.shape[0]))  # the background's bias is shared
        parts, tiles, not_converged, done = [], [], 0, 0
        extent = extent_of(X)  # where the shared bias acts
        for t in order:
            box, sel, n = boxes[t], selections[t], int(counts[t])
            if n >= min_points:
                est = AutomorphingHilbertMap(**template.get_params(deep=False))
                est.set_params(posterior__bias=True if bias == "shared" else bias,
                               random_state=int(seeds[t]))
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", ConvergenceWarning)
                    est._fit(X[sel], y[sel].astype(np.float64), background)
                for w in caught:
                    if not issubclass(w.category, ConvergenceWarning):
                        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
                if bias == "shared":
                    bias, bias_var = est.bias_mean_, est.bias_var_
                not_converged += int(checked["tol"] is not None and not est.converged_)
                # ownership by the hinge's prior centre (its initial position): hinges on the
                # occupied points start at the same cell centroids in neighbouring tiles, so
                # exactly one copy of each is kept even when the fitted copies drift across
                own = np.floor((est.initial_hinges_ - origin) / size).astype(np.int64)
                own[:, 0] = np.clip(own[:, 0], 0, nx - 1)
                own[:, 1] = np.clip(own[:, 1], 0, ny - 1)
                keep = (own[:, 0] * ny + own[:, 1]) == t
                km = est._own_kernel_map().select(keep)
                km.extra["tile"] = np.full(len(km), t, dtype=np.int64)
                parts.append(km)
                tiles.append({"index": int(t), "box": [float(v) for v in box], "n_points": n,
                              "n_kernels": int(keep.sum()), "n_iter": est.n_iter_,
                              "converged": est.converged_, "fit_time": est.fit_time_})
                log.debug("tile %d (%d/%d): %d points, %d kernels kept, %.1f s", t, done + 1,
                          boxes.shape[0], n, int(keep.sum()), est.fit_time_)
                if on_region is not None:
                    on_region(done + 1, boxes.shape[0],
                              _join(parts, background, bias, bias_var, cutoff, extent)[0])
            elif bias == "shared":
                raise ValidationError(f"no tile has at least min_points={min_points} points")
            done += 1
            if callback is not None:
                callback(done, boxes.shape[0])
        if not parts:
            raise ValidationError(f"no tile has at least min_points={min_points} points")
        tiles.sort(key=lambda d: d["index"])
        self.kernel_map_, self.bias_, self.bias_var_ = _join(parts, background, bias, bias_var,
                                                             cutoff, extent)
        self.tiles_ = tiles
        self.fit_time_ = time.perf_counter() - t0
        if not_converged:
            warnings.warn(
                f"ABHM did not converge in {not_converged} of {len(tiles)} tiles within "
                f"objective.n_steps={checked['n_steps']}; increase objective.n_steps or "
                "objective.lr of the estimator",
                ConvergenceWarning, stacklevel=2)
        return self

    def fit_scans(self, scans, *, free_density: float | None = None, margin: float | None = None,
                  free_range: float | None = None, random_state=None,
                  callback=None, on_region=None) -> TiledABHM:
        """Sample labelled points from every scan (:func:`potmap.data.scans_to_points`), fit.

        Parameters
        ----------
        scans : ScanSequence or iterable of Scan
        free_density, margin : float, optional
            Free points per metre of beam and the fraction left out at its ends (defaults of
            :mod:`potmap.data.sampling`).
        free_range : float, optional
            Free length credited to a beam with no return (default: the scan's reach, the 90 %
            quantile of its hit ranges; at most the scan's ``max_range``; 0 drops such beams).
        random_state : None or int, optional
            Seeds the sampling (default the map's ``random_state``).
        callback : callable, optional
            ``callback(done_tiles, total_tiles)``.
        on_region : callable, optional
            ``on_region(done_tiles, total_tiles, kernel_map_so_far)`` (see :meth:`fit`).
        """
        from ...data.sampling import check_sampling, scans_to_points

        fd, mg, fr = check_sampling(free_density, margin, free_range)
        pts = scans_to_points(
            scans, free_density=fd, margin=mg, free_range=fr,
            random_state=self.random_state if random_state is None else random_state)
        if len(pts) == 0:
            raise ValidationError("the scans gave no labelled points")
        return self.fit(pts.X, pts.y, groups=pts.scan, callback=callback, on_region=on_region)

    # ------------------------------------------------------------------ prediction
    def _check_fitted(self) -> None:
        if not hasattr(self, "kernel_map_"):
            raise NotFittedError("this TiledABHM is not fitted yet; call fit first")

    def __len__(self) -> int:
        self._check_fitted()
        return len(self.kernel_map_)

    @property
    def n_kernels_(self) -> int:
        return len(self)

    def to_kernel_map(self) -> KernelMap:
        """The joined map (shared, not copied)."""
        self._check_fitted()
        return self.kernel_map_

    def predict_logit(self, X) -> tuple[np.ndarray, np.ndarray]:
        return self.to_kernel_map().predict_logit(X)

    def predict_proba(self, X, *, method: str = "plugin", n_samples: int = 32) -> np.ndarray:
        """``(n, 2)`` array ``[P(free), P(occupied)]`` (see :meth:`predict_std`)."""
        if method == "mc":
            return proba_columns(self.predict_std(X, method="mc", n_samples=n_samples)[0])
        check_in("method", method, ("plugin", "mc"))
        return proba_columns(probit_probability(*self.predict_logit(X)))

    def predict(self, X) -> np.ndarray:
        return (self.predict_proba(X)[:, 1] > 0.5).astype(np.int8)

    def predict_std(self, X, *, method: str = "plugin", n_samples: int = 32
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Probability and std: plug-in (``"plugin"``) or Monte Carlo over ``q(h, gamma)``."""
        check_in("method", method, ("plugin", "mc"))
        if method == "plugin":
            return probability_mean_std(*self.predict_logit(X))
        km = self.to_kernel_map()
        X = check_points("X", X)
        t = km.bias_taper(X)  # where the bias acts
        return mc_predict(X, km.hinges, km.extra["hinge_scale"], km.extra["log_gamma_loc"],
                          km.extra["log_gamma_scale"], km.weight_mean, km.weight_var,
                          km.bias_mean * t, km.bias_var * t * t,
                          cutoff=km.cutoff,
                          n_samples=check_int("n_samples", n_samples, minimum=1),
                          rng=check_random_state(self.random_state),
                          extra_var=km.lattice_variance(X) if km.lattices else None)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write a versioned npz file atomically (loads without pickle)."""
        self._check_fitted()
        km = self.kernel_map_
        params = {k: getattr(self, k) for k in _TILE_PARAMS}
        rs = params["random_state"]
        params["random_state"] = int(rs) if isinstance(rs, (int, np.integer)) else None
        meta = {"params": params, "estimator": self._template()._meta_params(),
                "bias": self.bias_, "bias_var": self.bias_var_, "cutoff": km.cutoff,
                "bias_extent": None if km.bias_extent is None else list(km.bias_extent),
                "bias_reach": km.bias_reach, "tiles": self.tiles_,
                "fit_time": float(self.fit_time_)}
        arrays = {"hinges": km.hinges, "gammas": km.gammas, "weight_mean": km.weight_mean,
                  "weight_var": km.weight_var}
        arrays.update({f"extra__{k}": v for k, v in km.extra.items()})
        meta["lattices"], lattice_arrays = lattices_to_file(km.lattices, "lattice")
        arrays.update(lattice_arrays)
        return save_npz(path, kind=_KIND, version=_VERSION, meta=meta, arrays=arrays)

    @classmethod
    def load(cls, path: str | Path) -> TiledABHM:
        """Read a file written by :meth:`save`."""
        meta, arr = load_npz(path, kind=_KIND, versions=(1, _VERSION))
        try:
            # files written before the background parameter were fitted without one
            model = cls(AutomorphingHilbertMap(**params_from_json(meta["estimator"],
                                                                  background_default=None)),
                        **meta["params"])
            model.bias_ = float(meta["bias"])
            model.bias_var_ = float(meta["bias_var"])
            model.kernel_map_ = KernelMap(
                arr["hinges"], arr["gammas"], arr["weight_mean"], arr["weight_var"],
                model.bias_, model.bias_var_, float(meta["cutoff"]),
                {k[7:]: v for k, v in arr.items() if k.startswith("extra__")},
                lattices_from_file(meta.get("lattices", []), arr, "lattice"),
                meta.get("bias_extent"), meta.get("bias_reach"))
            model.tiles_ = list(meta["tiles"])
            model.fit_time_ = float(meta.get("fit_time", 0.0))
        except (KeyError, TypeError, ValueError, AttributeError, IndexError,
                OverflowError) as exc:  # ValidationError is a ValueError
            raise FileFormatError(f"{path}: abhm-tiled file is missing or has a bad entry "
                                  f"({exc})") from None
        for k in ("hinge_scale", "log_gamma_loc", "log_gamma_scale"):
            if k not in model.kernel_map_.extra:
                raise FileFormatError(f"{path}: abhm-tiled file lacks per-kernel {k!r}")
        return model


def _join(parts: list[KernelMap], background: KernelMap | None, bias, bias_var: float,
          cutoff: float, extent) -> tuple[KernelMap, float, float]:
    """``(kernel map, bias, bias variance)`` of the tiles' kept kernels (in tile order, the
    background's first) with the shared bias (``bias`` False: none), which acts over
    ``extent`` (the data it was learned on) and fades beyond it."""
    b, bv = 0.0 if bias is False else float(bias), float(bias_var)
    parts = sorted(parts, key=lambda km: int(km.extra["tile"][0]) if len(km) else -1)
    if background is not None:  # the joined map's bias: the background's plus the shared
        parts.insert(0, background)
        b += background.bias_mean
        bv += background.bias_var
    km = KernelMap.concatenate(parts, bias_mean=b, bias_var=bv, cutoff=cutoff,
                               bias_extent=extent)
    return km, b, bv


def fit_abhm_scans(scans, *, region_size: float = 40.0, border: float = 5.0, bias="shared",
                   min_points: int = 20, free_density: float | None = None,
                   margin: float | None = None, free_range: float | None = None,
                   random_state=None, callback=None, on_region=None, **params) -> TiledABHM:
    """Map a scan sequence with ABHM by regions: labelled points, tiles, one joined map.

    The one-call entry for ``potmap fit --model abhm`` and the evaluation runner. ``params``
    are :class:`AutomorphingHilbertMap` parameters (``features=``, ``posterior=``,
    ``objective=``, ``area=``, ...; the flat keywords of earlier releases, ``n_steps=``, still
    work with a ``DeprecationWarning``); the result predicts like any model
    (``predict_proba``, ``predict_std``), saves as an ``abhm-tiled`` file and exports with
    ``to_kernel_map()``.

    Parameters
    ----------
    scans : ScanSequence or iterable of Scan
    region_size, border, bias, min_points : see :class:`TiledABHM`
    free_density, margin, free_range : float, optional
        Beam sampling, as in :meth:`TiledABHM.fit_scans`.
    random_state : None or int, seeds the sampling and the tiles
    callback : callable, optional, ``callback(done_tiles, total_tiles)``
    on_region : callable, optional
        ``on_region(done_tiles, total_tiles, kernel_map_so_far)`` after each fitted tile
        (:meth:`TiledABHM.fit`).

    Examples
    --------
    >>> from potmap.sim import simulate                       # doctest: +SKIP
    >>> model = fit_abhm_scans(simulate("indoor", n_scans=20), random_state=0,
    ...                        objective=ObjectiveConfig(n_steps=20))  # doctest: +SKIP
    >>> model.save("map.npz")                                 # doctest: +SKIP
    """
    names = AutomorphingHilbertMap._param_names()
    unknown = set(params) - set(names) - set(FLAT)
    if unknown:
        raise ValidationError(f"unknown ABHM parameter(s) {sorted(unknown)}; allowed: "
                              f"{sorted(names)} (and, deprecated, their fields by name)")
    flat = {k: params.pop(k) for k in list(params) if k in FLAT}
    if flat:  # the flat keywords of earlier releases, put into their configs
        params.update(fold_flat("fit_abhm_scans", {k: v for k, v in params.items()
                                                   if k in ("features", "posterior",
                                                            "objective")}, flat))
    params.setdefault("random_state", random_state)
    tiled = TiledABHM(AutomorphingHilbertMap(**params), region_size=region_size, border=border,
                      bias=bias, min_points=min_points, random_state=random_state)
    return tiled.fit_scans(scans, free_density=free_density, margin=margin,
                           free_range=free_range, random_state=random_state, callback=callback,
                           on_region=on_region)
