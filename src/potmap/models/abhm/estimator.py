"""``AutomorphingHilbertMap``: the ABHM estimator (scikit-learn conventions).

Fitting wires the pieces of the subpackage together (the GPyTorch split):

* :class:`~potmap.models.abhm.features.NeighbourList` -- sparse (point, kernel) pairs, rebuilt
  when hinges drift or kernels widen;
* :class:`~potmap.models.abhm.posterior.VariationalPosterior` and
  :class:`~potmap.models.abhm.posterior.ABHMPrior` -- ``q(h) q(gamma) q(w)`` and ``p``;
* :class:`~potmap.models.abhm.likelihood.BernoulliLogitLikelihood`;
* :class:`~potmap.models.abhm.objective.VariationalELBO` -- the MC ELBO, maximised with Adam.

Fitted parameters are kept as numpy arrays; prediction goes through the common
:class:`~potmap.models.kernel_map.KernelMap` (plug-in) or a Monte Carlo average over
``q(h, gamma)`` with ``w`` integrated out.
"""

from __future__ import annotations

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
    check_positive,
    check_random_state,
)
from ...errors import ConvergenceWarning, NotFittedError, ValidationError
from ...features import DEFAULT_CUTOFF, extent_of, gamma_to_lengthscale, lengthscale_to_gamma
from ..kernel_map import KernelMap
from ..predictive import proba_columns, probability_mean_std, probit_probability
from .background import BACKGROUNDS, fit_background
from .features import NeighbourList
from .files import load_abhm, save_abhm
from .hinges import hit_hinges, initial_hinges
from .likelihood import BernoulliLogitLikelihood
from .objective import VariationalELBO
from .posterior import ABHMPrior, VariationalPosterior
from .prediction import mc_predict
from .warm_start import _jj_weights

__all__ = ["AutomorphingHilbertMap", "initial_hinges", "hit_hinges", "mc_predict",
           "NO_BACKGROUND"]

log = logging.getLogger(__name__)

#: ABHM without a background, as in earlier releases (``AutomorphingHilbertMap(**NO_BACKGROUND)``):
#: no BHM under the kernels, up to 500 steps with the early stop (the transport's source maps
#: and the paper experiments keep it)
NO_BACKGROUND = {"background": None, "n_steps": 500, "tol": 0.01}
_SCALE_GAIN = 5.0
#: the default ``prior_weight_std`` without (False) and over (True) a background
_WEIGHT_STD = {False: 10.0, True: 3.0}
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
#: the constructor parameters (kept for callers; get_params reads the signature)
_PARAMS = ("hinge_spacing", "hit_spacing", "n_hinges", "hinges", "init", "area", "prune_empty", "lengthscale",
           "prior_hinge_std", "prior_gamma_shape", "prior_gamma_rate", "prior_weight_std",
           "prior_bias_std", "bias", "background", "init_weights", "n_samples", "n_steps", "lr", "batch_size", "tol",
           "refresh_margin", "cutoff", "device", "dtype", "n_threads", "random_state")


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
    hinge_spacing : float, default 1.0
        Mean distance between the space-filling initial hinges (m):
        ``n_hinges = area / hinge_spacing^2`` before pruning.
    hit_spacing : float, default 0.2
        With ``init="hits"``: one extra initial hinge per ``hit_spacing`` square cell that holds
        occupied points, at their centroid (thin structures need their own kernels;
        ``docs/abhm.md``).
    n_hinges : int, optional
        Number of space-filling initial hinges (overrides ``hinge_spacing``).
    hinges : (M, 2) array, optional
        Given initial hinges (overrides all of the above).
    init : {"hits", "halton", "grid"}, default "hits"
        ``"halton"``: a scrambled Halton set over ``area``; ``"grid"``: a regular grid;
        ``"hits"``: Halton hinges plus hinges on the occupied points (Halton hinges closer than
        ``hinge_spacing / 2`` to one of those are dropped). ``"hits"`` reaches the BHM's accuracy
        with fewer kernels (``docs/abhm.md``).
    area : (xmin, ymin, xmax, ymax), optional
        Where initial hinges go; default the bounding box of ``X``.
    prune_empty : bool, default True
        Drop initial hinges with no data point within their initial truncation radius.
    lengthscale : float, optional
        Initial lengthscale (median of ``q(gamma)``) of every kernel; default half the spacing
        of its kind (``0.5 * hit_spacing`` on hits, ``0.5 * hinge_spacing`` elsewhere).
    prior_hinge_std : float, optional
        ``s_h`` in metres; default the smallest initial spacing (``hit_spacing`` with
        ``init="hits"``, else ``hinge_spacing``). The authors' 10 m is looser than a map needs
        and measurably worse (``docs/abhm.md``).
    prior_gamma_shape, prior_gamma_rate : float, default 1.05 and 0.03
        Gamma prior on the precisions: the authors' shape; their rate 12 (prior mean
        lengthscale 2.4 m) forces wide kernels. Rate 0.03 (prior mean lengthscale 0.12 m, as
        narrow as the finest hit kernels) suits ``hit_spacing`` 0.2 m
        (``docs/architecture.md``, ``docs/abhm.md``).
    prior_weight_std : float, optional
        ``s_w`` of the kernel weights; default 3.0 over a background, 10.0 without one. Without
        a background the authors' 900 makes maps over-confident and 3 under-fits; over the
        BHM background, which carries most of the map, the kernels only correct it, and 3 keeps
        the correction from growing confident where held-out scans look (dev logs,
        ``docs/defaults.md``).
    prior_bias_std : float, default 0.3
        ``s_b`` of the bias weight. A loose prior (10) lets the bias run to -10: the map then
        calls every gap between hits "free" with confidence. 0.3 keeps it near -4.5, so
        free space is carried by kernels and unseen space stays uncertain
        (``docs/architecture.md``, ``docs/abhm.md``).
    bias : bool or float, default True
        True: a learned bias weight; a float: a fixed bias of that value (tiles share one);
        False: no bias (unseen space predicts 0.5).
    background : {None, "bhm", "coarse"}, default "bhm"
        ``"bhm"``: fit a :class:`~potmap.models.bhm.BayesianHilbertMap` with its defaults first
        (sequentially on the same points, a scan per update with ``fit(..., groups=)``; every
        lattice hinge kept, so it is as uncertain as the BHM away from the data) and learn the
        automorphing kernels as a correction of its
        logit, which enters the ELBO as a fixed per-point mean and variance; the warm start of
        ``q(w)`` then starts from the BHM's prediction, and the map predicts with both kernel
        sets. ``"coarse"``: the same with a coarse BHM only (a 2 m lattice of 1 m kernels and
        a bias). None: no background (then use ``NO_BACKGROUND``'s 500 steps with the early
        stop). See ``potmap.models.abhm.background`` and ``docs/defaults.md``.
    init_weights : {"jj", "zero"}, default "jj"
        Start ``q(w)`` from the Jaakkola-Jordan mean-field solution for the initial geometry
        (a few sparse CG solves), or from zero.
    n_samples : int, default 4
        Geometry samples ``S`` per ELBO step (the authors use 19; 4 beats 1 and 2 here).
    n_steps : int, default 50
        Maximum Adam steps. Over the BHM background 50 steps from the warm start do as well as
        500 with the early stop on the dev logs, at a fraction of the time
        (``docs/defaults.md``); without a background use 500 (``NO_BACKGROUND``).
    lr : float, default 0.02
        Adam learning rate (hinge means use ``lr * hinge_spacing`` metres).
    batch_size : int, default 32768
        Points per step; full batch when ``n <= batch_size``, else minibatches with the
        ``N / B`` likelihood scaling.
    tol : float or None, default None
        None runs all ``n_steps``; a float (``NO_BACKGROUND``: 0.01) stops when the ELBO
        (averaged over windows of 25 steps) rose over the last window by less than ``tol``
        times its total rise since the first window (judged from 100 steps on). Otherwise a :class:`~potmap.errors.ConvergenceWarning` names the fix.
    refresh_margin : float, optional
        Drift (m) a hinge may make before the neighbour lists are rebuilt; default a quarter
        of the smallest initial spacing (``hit_spacing`` with ``init="hits"``). Lists are also
        rebuilt when a kernel widens by more than 10%; both are checked every 5 steps.
    cutoff : float, default 3.5
        Feature truncation radius in lengthscales.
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
    >>> m = AutomorphingHilbertMap(n_steps=50, tol=None, random_state=0).fit(X, y)
    >>> bool(m.predict_proba([[3.5, 2.0]])[0, 1] > 0.8)
    True
    """

    def __init__(self, *, hinge_spacing: float = 1.0, hit_spacing: float = 0.2,
                 n_hinges: int | None = None, hinges=None, init: str = "hits", area=None, prune_empty: bool = True,
                 lengthscale: float | None = None, prior_hinge_std: float | None = None,
                 prior_gamma_shape: float = 1.05, prior_gamma_rate: float = 0.03,
                 prior_weight_std: float | None = None, prior_bias_std: float = 0.3,
                 bias: bool | float = True, background: str | None = "bhm",
                 init_weights: str = "jj", n_samples: int = 4, n_steps: int = 50,
                 lr: float = 0.02, batch_size: int = 32768, tol: float | None = None,
                 refresh_margin: float | None = None, cutoff: float = DEFAULT_CUTOFF,
                 device: str = "cpu", dtype: str = "float32", n_threads: int | None = 1,
                 random_state=None) -> None:
        self.hinge_spacing = hinge_spacing
        self.hit_spacing = hit_spacing
        self.n_hinges = n_hinges
        self.hinges = hinges
        self.init = init
        self.area = area
        self.prune_empty = prune_empty
        self.lengthscale = lengthscale
        self.prior_hinge_std = prior_hinge_std
        self.prior_gamma_shape = prior_gamma_shape
        self.prior_gamma_rate = prior_gamma_rate
        self.prior_weight_std = prior_weight_std
        self.prior_bias_std = prior_bias_std
        self.bias = bias
        self.background = background
        self.init_weights = init_weights
        self.n_samples = n_samples
        self.n_steps = n_steps
        self.lr = lr
        self.batch_size = batch_size
        self.tol = tol
        self.refresh_margin = refresh_margin
        self.cutoff = cutoff
        self.device = device
        self.dtype = dtype
        self.n_threads = n_threads
        self.random_state = random_state

    # ------------------------------------------------------------------ params


    def _validated(self) -> dict:
        spacing = check_positive("hinge_spacing", self.hinge_spacing)
        if isinstance(self.bias, bool) or self.bias is None:
            bias_mode, bias_value = ("learn" if self.bias else "none"), 0.0
        else:
            try:
                bias_value = float(self.bias)
            except (TypeError, ValueError):
                raise ValidationError(
                    f"bias must be True, False or a number (a fixed bias), got {self.bias!r}"
                ) from None
            if not math.isfinite(bias_value):
                raise ValidationError(f"bias must be finite, got {self.bias!r}")
            bias_mode = "fixed"
        dtype = self.dtype
        if isinstance(dtype, torch.dtype):
            dtype = {v: k for k, v in _DTYPES.items()}.get(dtype, str(dtype))
        check_in("dtype", dtype, tuple(_DTYPES))
        ls = check_optional(check_positive, "lengthscale", self.lengthscale)
        background = self._validated_background()
        weight_std = check_optional(check_positive, "prior_weight_std", self.prior_weight_std)
        if weight_std is None:
            weight_std = _WEIGHT_STD[background is not None]
        return dict(
            spacing=spacing,
            n_hinges=check_optional(check_int, "n_hinges", self.n_hinges, minimum=1),
            init=check_in("init", self.init, ("hits", "halton", "grid")),
            hit_spacing=check_positive("hit_spacing", self.hit_spacing),
            lengthscale=ls,
            hinge_std=check_optional(check_positive, "prior_hinge_std", self.prior_hinge_std),
            gamma_shape=check_positive("prior_gamma_shape", self.prior_gamma_shape),
            gamma_rate=check_positive("prior_gamma_rate", self.prior_gamma_rate),
            weight_std=weight_std,
            bias_std=check_positive("prior_bias_std", self.prior_bias_std),
            bias_mode=bias_mode, bias_value=bias_value,
            background=background,
            init_weights=check_in("init_weights", self.init_weights, ("jj", "zero")),
            min_spacing=min(spacing, check_positive("hit_spacing", self.hit_spacing))
            if self.init == "hits" and self.hinges is None else spacing,
            n_samples=check_int("n_samples", self.n_samples, minimum=1),
            n_steps=check_int("n_steps", self.n_steps, minimum=1),
            lr=check_positive("lr", self.lr),
            batch_size=check_int("batch_size", self.batch_size, minimum=1),
            tol=check_optional(check_positive, "tol", self.tol),
            margin=check_optional(check_positive, "refresh_margin", self.refresh_margin),
            cutoff=check_positive("cutoff", self.cutoff),
            device=torch.device(self.device),
            dtype=_DTYPES[dtype],
            n_threads=check_optional(check_int, "n_threads", self.n_threads, minimum=1),
        )

    def _validated_background(self) -> str | None:
        if self.background is None or (isinstance(self.background, str)
                                       and self.background in BACKGROUNDS):
            return self.background
        raise ValidationError(f"background must be None or one of {BACKGROUNDS}, got "
                              f"{self.background!r}")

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
        if self.hinges is not None:
            H0 = check_points("hinges", self.hinges, allow_empty=False)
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
        if self.prune_empty:
            from scipy.spatial import cKDTree

            counts = np.asarray(cKDTree(X).query_ball_point(H0, r=p["cutoff"] * ls0,
                                                            return_length=True))
            keep = counts > 0
            if not keep.any():
                raise ValidationError(
                    "no initial hinge has a data point within its truncation radius; give "
                    "hinges near the data, a larger lengthscale, or prune_empty=False")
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
                    f"the ELBO became non-finite at step {step}; lower lr (now {p['lr']})")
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
            warnings.warn(f"ABHM did not converge in n_steps={p['n_steps']}: {why}; increase "
                          "n_steps or lr", ConvergenceWarning, stacklevel=3)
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
        out = {}
        for k, v in self.get_params().items():
            if k == "hinges":
                continue
            if k == "random_state":
                v = int(v) if isinstance(v, (int, np.integer)) and not isinstance(v, bool) \
                    else None
            if k == "area" and v is not None:
                v = [float(a) for a in v]
            if k == "dtype" and isinstance(v, torch.dtype):
                v = {t: s for s, t in _DTYPES.items()}[v]
            if k == "device":
                v = str(v)
            if isinstance(v, np.generic):
                v = v.item()
            out[k] = v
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
