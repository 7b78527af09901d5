"""``AutomorphingHilbertMap``: the ABHM estimator (scikit-learn conventions).

Fitting wires the pieces of the subpackage together (the GPyTorch split):

* :class:`~potmap.models.abhm.features.NeighbourList` -- sparse (point, kernel) pairs, rebuilt
  when hinges drift or kernels widen;
* :class:`~potmap.models.abhm.posterior.VariationalPosterior` and
  :class:`~potmap.models.abhm.posterior.ABHMPrior` -- ``q(h) q(gamma) q(w)`` and ``p``;
* :class:`~potmap.models.abhm.likelihood.BernoulliLogitLikelihood`;
* :class:`~potmap.models.abhm.objective.VariationalELBO` -- the MC ELBO, maximised with Adam.

Its settings follow the same split, one frozen config per part
(:mod:`~potmap.models.abhm.config`: ``features=FeatureConfig(...)``,
``posterior=PosteriorConfig(...)``, ``objective=ObjectiveConfig(...)``).

Fitted parameters are kept as numpy arrays; prediction goes through the common
:class:`~potmap.models.kernel_map.KernelMap` (plug-in) or a Monte Carlo average over
``q(h, gamma)`` with ``w`` integrated out.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ..._base import ParamsMixin
from ..._threads import torch_threads
from ..._validation import (
    check_in,
    check_int,
    check_labels,
    check_optional,
    check_points,
    check_random_state,
)
from ...errors import ConvergenceWarning, NotFittedError, ValidationError
from ...features import extent_of, gamma_to_lengthscale, lengthscale_to_gamma
from ..kernel_map import KernelMap
from ..predictive import proba_columns, probability_mean_std, probit_probability
from .background import fit_background
from .config import (
    CONFIGS,
    FLAT,
    FeatureConfig,
    ObjectiveConfig,
    PosteriorConfig,
    fold_flat,
    params_to_json,
)
from .features import NeighbourList
from .files import load_abhm, save_abhm
from .hinges import hit_hinges, initial_hinges
from .likelihood import BernoulliLogitLikelihood
from .objective import VariationalELBO
from .posterior import ABHMPrior, VariationalPosterior
from .prediction import mc_predict
from .warm_start import _jj_weights

__all__ = ["AutomorphingHilbertMap", "FeatureConfig", "PosteriorConfig", "ObjectiveConfig",
           "initial_hinges", "hit_hinges", "mc_predict", "NO_BACKGROUND"]

log = logging.getLogger(__name__)

#: ABHM without a background, as in earlier releases (``AutomorphingHilbertMap(**NO_BACKGROUND)``):
#: no BHM under the kernels, up to 500 steps with the early stop (the transport's source maps
#: and the paper experiments keep it). Its configs merge with further settings as the flat
#: dict of earlier releases did: ``grouped_params({"n_steps": 100}, base=NO_BACKGROUND)``.
NO_BACKGROUND = {"posterior": PosteriorConfig(background=None),
                 "objective": ObjectiveConfig(n_steps=500, tol=0.01)}
_SCALE_GAIN = 5.0
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _progress(history: list[float], window: int) -> tuple[float, float]:
    """ELBO rise over the last ``window`` steps and since the first window (window means)."""
    h = np.asarray(history, dtype=np.float64)
    w = max(1, min(window, h.size // 2))
    last, prev, first = h[-w:].mean(), h[-2 * w:-w].mean(), h[:w].mean()
    return float(last - prev), float(max(last - first, 0.0))


class AutomorphingHilbertMap(ParamsMixin):
    """Automorphing Bayesian Hilbert Map: kernels whose location, width and weight are learned.

    Generative model: ``h_m ~ N(h_m0, s_h^2 I)``, ``gamma_m ~ Gamma(a, b)``,
    ``w ~ N(0, s_w^2 I)`` (with a bias weight), ``y ~ Bernoulli(sigmoid(phi(x; h, gamma) . w))``.
    Fitted by stochastic VI (Monte Carlo ELBO, Adam) with ``q(h)`` Gaussian, ``q(gamma)``
    log-normal and ``q(w)`` diagonal Gaussian. See ``docs/abhm.md`` for how each default was
    chosen.

    Parameters
    ----------
    features : FeatureConfig, default FeatureConfig()
        The kernels: initial hinges (``hinge_spacing``, ``hit_spacing``, ``n_hinges``,
        ``hinges``, ``init``, ``prune_empty``), initial ``lengthscale`` and ``cutoff``
        (:class:`~potmap.models.abhm.config.FeatureConfig`).
    posterior : PosteriorConfig, default PosteriorConfig()
        The priors (``prior_hinge_std``, ``prior_gamma_shape``, ``prior_gamma_rate``,
        ``prior_weight_std``, ``prior_bias_std``), the ``bias``, the ``background`` map under
        the kernels and the start of ``q(w)`` (``init_weights``)
        (:class:`~potmap.models.abhm.config.PosteriorConfig`).
    objective : ObjectiveConfig, default ObjectiveConfig()
        The Monte Carlo ELBO and Adam: ``n_samples``, ``n_steps``, ``lr``, ``batch_size``,
        ``tol``, ``refresh_margin`` (:class:`~potmap.models.abhm.config.ObjectiveConfig`).
    area : (xmin, ymin, xmax, ymax), optional
        Where initial hinges go; default the bounding box of ``X``.
    device : str, default "cpu"
        Torch device used during ``fit`` (nothing touches it before).
    dtype : {"float32", "float64"}, default "float32"
        Precision of features and parameters during ``fit``; sums of the log-likelihood and
        the KL are accumulated in float64 either way.
    n_threads : int or None, default 1
        Torch intra-op threads during ``fit`` (restored afterwards); None keeps torch's
        setting. The per-step tensors are small, so more threads mostly add contention
        (``docs/abhm.md``).
    random_state : None or int
    **deprecated
        The flat keywords of earlier releases (``hinge_spacing=``, ``n_steps=``, ...; each is
        the field of that name of one config, :data:`~potmap.models.abhm.config.FLAT`): they
        still work for this release, with a ``DeprecationWarning`` naming the new spelling,
        and give the same model. A flat keyword given beside its config replaces that field.

    Attributes
    ----------
    hinges_, hinge_scales_ : (M, 2) posterior means and scales of the hinges
    gammas_ : (M,) median precisions ``exp(mu)``; log_gamma_loc_, log_gamma_scales_ : (M,)
    weights_mean_, weights_var_ : (M,) kernel weights; bias_mean_, bias_var_ : float
    extent_ : (xmin, ymin, xmax, ymax) of the training points: the bias acts there, fading
        beyond within :data:`~potmap.features.BIAS_REACH` (far away the map is its prior)
    initial_hinges_ : (M, 2) prior means of the hinges
    elbo_history_ : (n_iter_,) ELBO estimate per step
    n_iter_ : int; converged_ : bool; fit_time_ : float, seconds
    n_neighbour_builds_ : int, times the neighbour lists were built

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(0, 4, (400, 2)); y = (X[:, 0] > 2).astype(int)
    >>> m = AutomorphingHilbertMap(objective=ObjectiveConfig(n_steps=50),
    ...                            random_state=0).fit(X, y)
    >>> bool(m.predict_proba([[3.5, 2.0]])[0, 1] > 0.8)
    True
    >>> m.set_params(features__hinge_spacing=0.5).features.hinge_spacing
    0.5
    """

    def __init__(self, *, features: FeatureConfig = FeatureConfig(),
                 posterior: PosteriorConfig = PosteriorConfig(),
                 objective: ObjectiveConfig = ObjectiveConfig(), area=None,
                 device: str = "cpu", dtype: str = "float32", n_threads: int | None = 1,
                 random_state=None, **deprecated) -> None:
        configs = dict(features=features, posterior=posterior, objective=objective)
        if deprecated:  # the flat keywords of earlier releases, put into their configs
            configs = fold_flat("AutomorphingHilbertMap", configs, deprecated)
        self.features = configs["features"]
        self.posterior = configs["posterior"]
        self.objective = configs["objective"]
        self.area = area
        self.device = device
        self.dtype = dtype
        self.n_threads = n_threads
        self.random_state = random_state

    # ------------------------------------------------------------------ params
    def __getattr__(self, name: str):
        # the flat attributes of earlier releases (m.n_steps is m.objective.n_steps)
        group = FLAT.get(name)
        if group is None or group not in self.__dict__:
            return object.__getattribute__(self, name)
        warnings.warn(f"AutomorphingHilbertMap.{name} is deprecated and will be removed in the "
                      f"next release; use .{group}.{name}", DeprecationWarning, stacklevel=2)
        return getattr(self.__dict__[group], name)

    def __setattr__(self, name: str, value) -> None:
        # writing a flat attribute of earlier releases sets that field of its config
        group = FLAT.get(name)
        if group is not None and group in self.__dict__:
            warnings.warn(f"setting AutomorphingHilbertMap.{name} is deprecated and will be "
                          f"removed in the next release; use set_params({group}__{name}=...)",
                          DeprecationWarning, stacklevel=2)
            value = dataclasses.replace(self.__dict__[group], **{name: value})
            name = group
        object.__setattr__(self, name, value)

    def set_params(self, **params) -> AutomorphingHilbertMap:
        """Set parameters (``features__hinge_spacing=`` replaces one field of a config); the
        flat names of earlier releases (``hinge_spacing=``) still work, with a
        ``DeprecationWarning``."""
        flat = [k for k in params if k in FLAT]
        if flat:
            warnings.warn(f"set_params({', '.join(f'{k}=' for k in flat)}) is deprecated and "
                          "will be removed in the next release; use "
                          f"set_params({', '.join(f'{FLAT[k]}__{k}=' for k in flat)})",
                          DeprecationWarning, stacklevel=2)
            params = {(f"{FLAT[k]}__{k}" if k in FLAT else k): v for k, v in params.items()}
        return super().set_params(**params)

    def _validated(self) -> dict:
        """Every setting checked (the configs' :meth:`check`, naming ``group.field``), in the
        internal names the fit uses."""
        for group, cls in CONFIGS.items():
            if not isinstance(getattr(self, group), cls):
                raise ValidationError(f"{group} must be a {cls.__name__}, got "
                                      f"{getattr(self, group)!r}")
        f, q, o = self.features.check(), self.posterior.check(), self.objective.check()
        dtype = self.dtype
        if isinstance(dtype, torch.dtype):
            dtype = {v: k for k, v in _DTYPES.items()}.get(dtype, str(dtype))
        check_in("dtype", dtype, tuple(_DTYPES))
        spacing = f["hinge_spacing"]
        return dict(
            spacing=spacing, n_hinges=f["n_hinges"], init=f["init"], hinges=f["hinges"],
            hit_spacing=f["hit_spacing"], lengthscale=f["lengthscale"],
            prune_empty=f["prune_empty"], cutoff=f["cutoff"],
            min_spacing=min(spacing, f["hit_spacing"])
            if f["init"] == "hits" and f["hinges"] is None else spacing,
            **q,
            n_samples=o["n_samples"], n_steps=o["n_steps"], lr=o["lr"],
            batch_size=o["batch_size"], tol=o["tol"], margin=o["refresh_margin"],
            device=torch.device(self.device),
            dtype=_DTYPES[dtype],
            n_threads=check_optional(check_int, "n_threads", self.n_threads, minimum=1),
        )

    # ------------------------------------------------------------------ fitting
    def fit(self, X, y, *, groups=None) -> AutomorphingHilbertMap:
        """Fit ``q(h, gamma, w)`` to points ``X`` (n, 2) with 0/1 labels ``y`` (n,).

        ``groups`` (n,), optional: the scan each point came from (points of a scan
        consecutive); the background BHM then absorbs one scan per ``partial_fit``
        (:func:`~potmap.models.abhm.background.chunks`).

        Raises
        ------
        ValidationError
            For no points, non-finite coordinates, labels other than 0/1, a single class, or a
            bad parameter.
        """
        X = check_points("X", X, allow_empty=False)
        y = check_labels("y", y, X.shape[0])
        if y.min() == y.max():
            cls = "occupied (1)" if y[0] == 1 else "free (0)"
            raise ValidationError(
                f"y has one class only (all {cls}); ABHM needs both occupied and free points. "
                "Fit by regions (TiledABHM), which handles one-class regions, or add free samples")
        return self._fit(X, y.astype(np.float64), groups=groups)

    def _initial_geometry(self, X: np.ndarray, y: np.ndarray, p: dict, rng
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Initial hinges and per-kernel initial lengthscales."""
        if p["hinges"] is not None:
            H0 = p["hinges"]
            ls0 = np.full(H0.shape[0], p["lengthscale"] or 0.5 * p["spacing"])
        else:
            area = self.area
            if area is None:
                lo, hi = X.min(0), X.max(0)
                area = (lo[0], lo[1], hi[0], hi[1])
            method = "halton" if p["init"] == "hits" else p["init"]
            H0 = initial_hinges(area, spacing=p["spacing"], n_hinges=p["n_hinges"],
                                method=method, random_state=rng)
            ls0 = np.full(H0.shape[0], p["lengthscale"] or 0.5 * p["spacing"])
            if p["init"] == "hits" and (y == 1).any():
                Hh = hit_hinges(X[y == 1], p["hit_spacing"])
                from scipy.spatial import cKDTree

                far = cKDTree(Hh).query(H0)[0] > 0.5 * p["spacing"]
                H0 = np.vstack([Hh, H0[far]])
                ls0 = np.concatenate([np.full(Hh.shape[0], p["lengthscale"]
                                              or 0.5 * p["hit_spacing"]), ls0[far]])
        if p["prune_empty"]:
            from scipy.spatial import cKDTree

            counts = np.asarray(cKDTree(X).query_ball_point(H0, r=p["cutoff"] * ls0,
                                                            return_length=True))
            keep = counts > 0
            if not keep.any():
                raise ValidationError(
                    "no initial hinge has a data point within its truncation radius; give "
                    "hinges near the data, a larger lengthscale, or "
                    "features=FeatureConfig(prune_empty=False)")
            H0, ls0 = H0[keep], ls0[keep]
        return H0, lengthscale_to_gamma(ls0)

    def _fit(self, X: np.ndarray, y: np.ndarray, background: KernelMap | None = None,
             groups=None) -> AutomorphingHilbertMap:
        """Fit; ``background`` is a fitted background map (``TiledABHM`` fits one per map)."""
        p = self._validated()
        with torch_threads(p["n_threads"]):
            return self._fit_inner(X, y, p, background, groups)

    def _fit_inner(self, X: np.ndarray, y: np.ndarray, p: dict,
                   background: KernelMap | None, groups=None) -> AutomorphingHilbertMap:
        t_start = time.perf_counter()
        self.extent_ = extent_of(X)  # where the bias acts
        rng = check_random_state(self.random_state)
        seed = int(rng.integers(2 ** 62))
        gen = torch.Generator(device=p["device"]).manual_seed(seed)
        if background is None and p["background"] is not None:
            background = fit_background(X, y, p["background"], p["cutoff"], groups)
        offset = None if background is None else background.predict_logit(X)
        H0, g0 = self._initial_geometry(X, y, p, rng)
        n, m = X.shape[0], H0.shape[0]
        bias_mode = p["bias_mode"]
        # a learned bias starts at the log-odds of the data (at 0 over a background, which
        # has its own)
        rate = float(np.clip(y.mean(), 1e-3, 1 - 1e-3))
        bias_init = (0.0 if offset is not None else math.log(rate / (1 - rate))) \
            if bias_mode == "learn" else p["bias_value"]
        q = VariationalPosterior(H0, g0, hinge_scale=0.05 * p["spacing"],
                                 log_gamma_scale=0.05, weight_scale=0.5, bias=bias_mode,
                                 bias_value=bias_init, dtype=p["dtype"], device=p["device"])
        hinge_std = p["min_spacing"] if p["hinge_std"] is None else p["hinge_std"]
        prior = ABHMPrior(H0.copy(), hinge_std, p["gamma_shape"], p["gamma_rate"],
                          p["weight_std"], p["bias_std"])
        if p["init_weights"] == "jj":
            wm, wv = _jj_weights(X, y, H0, g0, prior_var=p["weight_std"] ** 2,
                                 bias_mode=bias_mode, bias_value=bias_init,
                                 bias_var0=p["bias_std"] ** 2, cutoff=p["cutoff"],
                                 offset=offset)
            with torch.no_grad():
                q.weight_loc.copy_(torch.as_tensor(wm[:m]))
                q.raw_weight_scale.copy_(q.constraint.inverse(torch.as_tensor(np.sqrt(wv[:m]))))
                if bias_mode == "learn":
                    q.bias_loc.copy_(torch.as_tensor(wm[m]))
                    q.raw_bias_scale.copy_(q.constraint.inverse(torch.as_tensor(np.sqrt(wv[m]))))
        objective = VariationalELBO(BernoulliLogitLikelihood(), q, prior, n, p["cutoff"])
        # Adam sets the step size per parameter: hinge means move lr * spacing metres, the
        # raw (softplus, ~log) scales _SCALE_GAIN times faster than the means (the authors use a
        # 120x gain on the weight scales), everything else lr per step
        named = dict(q.named_parameters())
        scales = [t for k, t in named.items() if k.startswith("raw_")]
        means = [t for k, t in named.items() if not k.startswith("raw_") and k != "hinge_loc"]
        opt = torch.optim.Adam([{"params": [q.hinge_loc], "lr": p["lr"] * p["spacing"]},
                                {"params": scales, "lr": p["lr"] * _SCALE_GAIN},
                                {"params": means, "lr": p["lr"]}])
        margin = 0.25 * p["min_spacing"] if p["margin"] is None else p["margin"]
        nl = NeighbourList(X, cutoff=p["cutoff"], margin=margin, slack=0.1)
        nl.build(H0, gamma_to_lengthscale(g0))
        dev, dt = p["device"], p["dtype"]
        Xt = torch.as_tensor(X, dtype=dt, device=dev)
        yt = torch.as_tensor(y, dtype=dt, device=dev)
        off_t = None if offset is None else tuple(torch.as_tensor(o, dtype=dt, device=dev)
                                                  for o in offset)
        full = n <= p["batch_size"]
        B = n if full else p["batch_size"]
        perm, pos = rng.permutation(n), 0
        cached = None
        history: list[float] = []
        window = 25
        converged = False
        step = 0
        for step in range(1, p["n_steps"] + 1):
            if step > 1 and step % 5 == 0:
                with torch.no_grad():
                    h_now = q.hinge_loc.detach().cpu().double().numpy()
                    ls_now = gamma_to_lengthscale(q.gamma_median.detach().cpu().double().numpy())
                if nl.needs_refresh(h_now, ls_now):
                    nl.build(h_now, ls_now)
                    cached = None
            if full:
                if cached is None:
                    r, c = nl.batch(None)
                    rows = torch.as_tensor(r, device=dev)
                    cached = (rows, torch.as_tensor(c, device=dev), Xt.index_select(0, rows))
                rows, cols, xr = cached
                xb, yb, ob = Xt, yt, off_t
            else:
                if pos + B > n:
                    perm, pos = rng.permutation(n), 0
                idx = perm[pos:pos + B]
                pos += B
                r, c = nl.batch(idx)
                rows, cols = torch.as_tensor(r, device=dev), torch.as_tensor(c, device=dev)
                it = torch.as_tensor(idx, device=dev)
                xb, yb = Xt[it], yt[it]
                ob = None if off_t is None else (off_t[0][it], off_t[1][it])
                xr = None
            terms = objective(xb, yb, rows, cols, n_samples=p["n_samples"], generator=gen, Xr=xr,
                              offset=ob)
            loss = -terms.elbo / n
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            val = float(terms.elbo.detach())
            if not math.isfinite(val):
                raise ValidationError(
                    f"the ELBO became non-finite at step {step}; lower objective.lr (now {p['lr']})")
            history.append(val)
            if step % 50 == 0 and log.isEnabledFor(logging.DEBUG):
                with torch.no_grad():
                    log.debug("step %d: ELBO %.1f (E log-lik %.1f, KL %.1f), median weight "
                              "scale %.3g, median lengthscale %.3g, %d pairs", step, val,
                              float(terms.expected_log_lik), float(terms.kl),
                              float(q.weight_scale.median()),
                              float(gamma_to_lengthscale(float(q.gamma_median.median()))),
                              nl.n_pairs)
            if p["tol"] is not None and step >= 4 * window and step % window == 0:
                gain, total = _progress(history, window)
                if gain < p["tol"] * total:
                    converged = True
                    break
        self._store(q, H0, history, step, converged, nl.n_builds, p)
        self.background_ = background
        self.fit_time_ = time.perf_counter() - t_start
        self.n_points_ = int(n)
        if not converged and p["tol"] is not None:
            if len(history) < 4 * window:
                why = f"convergence is judged from {4 * window} steps on"
            else:
                gain, total = _progress(history, window)
                why = (f"the ELBO still rose by {gain / max(total, 1e-12):.2g} of its total rise "
                       f"over the last {window} steps (tol={p['tol']})")
            warnings.warn(f"ABHM did not converge in objective.n_steps={p['n_steps']}: {why}; "
                          "increase objective.n_steps or objective.lr", ConvergenceWarning,
                          stacklevel=3)
        log.debug("ABHM fit: %d points, %d kernels, %d steps, %.2f s", n, m, step,
                  self.fit_time_)
        return self

    def _store(self, q: VariationalPosterior, H0, history, n_iter, converged, n_builds, p
               ) -> None:
        def np64(t):
            return t.detach().cpu().double().numpy().copy()

        with torch.no_grad():
            self.hinges_ = np64(q.hinge_loc)
            self.hinge_scales_ = np64(q.hinge_scale)
            self.log_gamma_loc_ = np64(q.log_gamma_loc)
            self.log_gamma_scales_ = np64(q.log_gamma_scale)
            self.weights_mean_ = np64(q.weight_loc)
            self.weights_var_ = np64(q.weight_var)
            self.bias_mean_ = float(q.bias_loc) if q.bias_mode != "none" else 0.0
            self.bias_var_ = float(q.bias_var)
        self.initial_hinges_ = np.asarray(H0, dtype=np.float64).copy()
        self.elbo_history_ = np.asarray(history, dtype=np.float64)
        self.n_iter_ = int(n_iter)
        self.converged_ = bool(converged)
        self.n_neighbour_builds_ = int(n_builds)
        self.cutoff_ = float(p["cutoff"])
        self._kmap = None

    # ------------------------------------------------------------------ state
    def _check_fitted(self) -> None:
        if not hasattr(self, "hinges_"):
            raise NotFittedError(
                "this AutomorphingHilbertMap is not fitted yet; call fit first")

    @property
    def gammas_(self) -> np.ndarray:
        """Median precisions ``exp(mu)`` of ``q(gamma)``."""
        self._check_fitted()
        return np.exp(self.log_gamma_loc_)

    @property
    def lengthscales_(self) -> np.ndarray:
        return gamma_to_lengthscale(self.gammas_)

    @property
    def n_kernels_(self) -> int:
        """Kernels of the map: the background's (if any) and the automorphing ones (the
        background's untouched lattice hinges are not kernels: ``to_kernel_map().n_untouched``)."""
        self._check_fitted()
        return int(self.hinges_.shape[0]) + self.n_background_kernels_

    @property
    def n_background_kernels_(self) -> int:
        self._check_fitted()
        bg = getattr(self, "background_", None)
        return 0 if bg is None else len(bg)

    def __len__(self) -> int:
        return self.n_kernels_

    # ------------------------------------------------------------------ prediction
    def _own_kernel_map(self) -> KernelMap:
        """The automorphing kernels and the bias alone (without the background)."""
        return KernelMap(self.hinges_, self.gammas_, self.weights_mean_, self.weights_var_,
                         self.bias_mean_, self.bias_var_, self.cutoff_,
                         {"hinge_scale": self.hinge_scales_, "log_gamma_loc": self.log_gamma_loc_,
                          "log_gamma_scale": self.log_gamma_scales_},
                         bias_extent=getattr(self, "extent_", None))

    def to_kernel_map(self) -> KernelMap:
        """The plug-in map: posterior-mean hinges, median gammas, ``q(w)`` means and variances.

        The variational scales travel along as per-kernel metadata (``extra``): ``hinge_scale``
        (M, 2), ``log_gamma_loc`` and ``log_gamma_scale`` (M,). With a background its kernels
        come first (scales 0) and the bias is the sum of both biases.
        """
        self._check_fitted()
        if getattr(self, "_kmap", None) is None:
            own, bg = self._own_kernel_map(), getattr(self, "background_", None)
            self._kmap = own if bg is None else KernelMap.concatenate(
                [bg, own], bias_mean=bg.bias_mean + own.bias_mean,
                bias_var=bg.bias_var + own.bias_var, extra_keys=list(own.extra),
                bias_extent=own.bias_extent)
        return self._kmap

    def predict_logit(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Plug-in mean and variance of the logit at ``X``."""
        return self.to_kernel_map().predict_logit(X)

    def predict_proba(self, X, *, method: str = "plugin", n_samples: int = 32) -> np.ndarray:
        """``(n, 2)`` array ``[P(free), P(occupied)]``.

        ``method="plugin"``: probit with the posterior means and median gammas (the authors'
        predictive); ``"mc"``: average over ``n_samples`` draws of ``q(h, gamma)``.
        """
        return proba_columns(self.predict_std(X, method=method, n_samples=n_samples)[0]
                             if method == "mc" else probit_probability(*self.predict_logit(X)))

    def predict(self, X) -> np.ndarray:
        """Occupied (1) where ``P(occupied) > 0.5``, else 0."""
        return (self.predict_proba(X)[:, 1] > 0.5).astype(np.int8)

    def predict_std(self, X, *, method: str = "plugin", n_samples: int = 32
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Occupancy probability and its standard deviation at ``X``.

        ``"plugin"``: under ``q(w)`` with the geometry at its posterior summary; ``"mc"``:
        under ``q(h, gamma, w)`` (seeded by ``random_state``).
        """
        check_in("method", method, ("plugin", "mc"))
        if method == "plugin":
            return probability_mean_std(*self.predict_logit(X))
        self._check_fitted()
        X = check_points("X", X)
        n_samples = check_int("n_samples", n_samples, minimum=1)
        rng = check_random_state(self.random_state)
        km = self.to_kernel_map()
        t = km.bias_taper(X)  # where the bias acts
        return mc_predict(X, km.hinges, km.extra["hinge_scale"], km.extra["log_gamma_loc"],
                          km.extra["log_gamma_scale"], km.weight_mean, km.weight_var,
                          km.bias_mean * t, km.bias_var * t * t,
                          cutoff=km.cutoff, n_samples=n_samples,
                          rng=rng, extra_var=km.lattice_variance(X) if km.lattices else None)

    # ------------------------------------------------------------------ files
    def _meta_params(self) -> dict:
        """The parameters as a file records them (configs as dicts, without initial hinges)."""
        out = params_to_json(self.get_params(deep=False))
        rs, area, dtype = out["random_state"], out["area"], out["dtype"]
        out["random_state"] = int(rs) if isinstance(rs, (int, np.integer)) \
            and not isinstance(rs, bool) else None
        out["area"] = None if area is None else [float(a) for a in area]
        if isinstance(dtype, torch.dtype):
            out["dtype"] = {t: s for s, t in _DTYPES.items()}[dtype]
        out["device"] = str(out["device"])
        return out

    def save(self, path: str | Path) -> Path:
        """Write a versioned npz file atomically (loads without pickle;
        :mod:`potmap.models.abhm.files`)."""
        self._check_fitted()
        return save_abhm(self, path)

    @classmethod
    def load(cls, path: str | Path) -> AutomorphingHilbertMap:
        """Read a file written by :meth:`save` (versions 1 and 2 too: see
        :mod:`potmap.models.abhm.files`)."""
        return load_abhm(cls, path)
