"""Step 3 of parameter transport: the high-quality couplings of an atom onto a sector.

:class:`Coupler`, built from a :class:`~potmap.transport.config.CouplingConfig`, solves the
couplings of the chosen atoms' samples (hits, and free points) onto their target sectors in
batches and debiases their barycentric maps by each atom's self-map. The hinges then move by
:class:`~potmap.transport.hinges.HingeMapper` (step 4); the pipeline is described in
:mod:`potmap.transport.pot`.

Units: the couplings' cost is the squared distance in metres (the normalised points times
``scale_m``), and eps is in m^2 (``eps_units="m2"``); settings of earlier releases
(``eps_units="max-cost"``) divide each problem's cost by its largest entry instead.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import ConvergenceWarning, ValidationError
from .atoms import AtomDictionary
from .config import CouplingConfig
from .ranking import _pad, _subsample
from .sinkhorn import sinkhorn_points

#: how a warning names the eps units
UNITS = {"m2": "m^2", "max-cost": "of each problem's largest cost"}


class Coupler:
    """Step 3: the high-quality couplings of atoms onto target sectors.

    Parameters
    ----------
    config : CouplingConfig
    atoms : AtomDictionary
        The dictionary (its kernels' median width resolves ``hq_eps="auto"``).
    rotations : (R, 2, 2) array
        The rotation matrices the ranking tries (a coupling starts from the chosen one).
    free_dtype : torch dtype
        Precision of the free-point solves (the ranking's).

    Attributes
    ----------
    eps : (float, float), the eps of the hit and of the free-point solves in
        ``config.eps_units``
    hq_hits, hq_free : list of arrays, every atom's fixed subsamples of each class
    iterations : dict, Sinkhorn iterations of the hit (``hq``) and free (``hq_free``) solves
    n_unconverged : int, solves that did not converge
    """

    def __init__(self, config: CouplingConfig, atoms: AtomDictionary, rotations: np.ndarray,
                 free_dtype) -> None:
        c = config.check()
        self.config = config
        self.eps = config.eps_for(atoms)
        self._dtype = c["dtype"]
        self._free_dtype = free_dtype
        # eps in m^2: the cost is the squared distance in metres, the normalised coordinates
        # times scale_m; "max-cost" (settings of earlier releases) divides each problem's
        # cost by its largest entry instead
        self._cost_norm = ("max" if c["eps_units"] == "max-cost" else 1.0 / atoms.scale_m ** 2)
        self._R = rotations
        self.hq_hits = [_subsample(a.hits, c["hq_samples"]) for a in atoms]
        self.hq_free = [_subsample(a.free, c["hq_free_samples"]) for a in atoms]
        self._self: dict[tuple[str, int], np.ndarray] = {}
        self.iterations = {"hq": 0, "hq_free": 0}
        self.n_unconverged = 0

    def rotate(self, P: np.ndarray, r: int) -> np.ndarray:
        """Points ``P`` rotated by rotation ``r``."""
        return P @ self._R[r].T

    def _settings(self, kind: str) -> tuple[float, float, object]:
        c = self.config
        if kind == "hits":
            return self.eps[0], c.hq_tol, self._dtype
        return self.eps[1], c.hq_free_tol, self._free_dtype

    def solve(self, kind: str, src: list[np.ndarray], tgt: list[np.ndarray]
              ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """One batch of couplings of one class (``"hits"`` or ``"free"``): the barycentric
        images of every source sample, converged flags and marginal errors (counted in
        :attr:`iterations` and :attr:`n_unconverged`)."""
        T, conv, err, n_it = self._solve(kind, src, tgt)
        self.n_unconverged += int((~conv).sum())
        self.iterations["hq" if kind == "hits" else "hq_free"] += n_it
        return T, conv, err

    def _solve(self, kind: str, src: list[np.ndarray], tgt: list[np.ndarray]):
        eps, tol, dtype = self._settings(kind)
        Xp, wx = _pad(src)
        Yp, wy = _pad(tgt)
        res = sinkhorn_points(Xp, Yp, wx, wy, eps=eps, cost_norm=self._cost_norm,
                              max_iter=self.config.hq_max_iter, tol=tol,
                              eps_scaling=True, eps_decay=0.25, iters_per_level=100,
                              level_tol=1e-3, dtype=dtype, warn=False)
        T = res.barycentric_map().double().numpy()
        return ([T[j, : src[j].shape[0]] for j in range(len(src))], res.converged.numpy(),
                res.marginal_error.double().numpy(), res.n_iter)

    def self_map(self, kind: str, a: int) -> np.ndarray:
        """Atom ``a``'s barycentric map onto itself (the entropic bias, for debiasing),
        computed on first use and cached."""
        key = (kind, a)
        if key not in self._self:
            P = (self.hq_hits if kind == "hits" else self.hq_free)[a]
            self._self[key] = P if P.shape[0] == 0 else self._solve(kind, [P], [P])[0][0]
        return self._self[key]

    def prepare(self) -> None:
        """Every atom's self-maps now (otherwise on first use, inside a scan's timing)."""
        if self.config.debias:
            for a in range(len(self.hq_hits)):
                self.self_map("hits", a)
                # free-point self-maps: used by oos_points="all" and by free-only sectors
                self.self_map("free", a)

    def debiased(self, kind: str, X: np.ndarray, T: np.ndarray, atom: int, rot: int
                 ) -> np.ndarray:
        """The barycentric images ``T`` of the rotated atom samples ``X``, debiased (when
        ``debias``) to ``X + T_st(X) - T_ss(X)``: an identical target moves nothing."""
        if not self.config.debias:
            return T
        return X + T - self.rotate(self.self_map(kind, atom), rot)

    def anchors(self, a: int, rot: int, hits: np.ndarray, free: np.ndarray, *,
                hits_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Atom ``a``'s samples (rotation ``rot``) and their debiased images on the target
        points ``hits`` and ``free`` (normalised): the anchors of the hinge map of one atom
        (free points too unless ``hits_only`` and there are hits). Unconverged couplings warn
        here (they are not counted in :attr:`n_unconverged`)."""
        c = self.config
        anchors, bad = [], 0
        for kind, X, Y, n in (("hits", self.hq_hits[a], hits, c.hq_samples),
                              ("free", self.hq_free[a], free, c.hq_free_samples)):
            if not X.shape[0] or not Y.shape[0] or kind != "hits" and anchors and hits_only:
                continue
            T, conv, _, _ = self._solve(kind, [X], [_subsample(Y, n)])
            bad += int((~conv).sum())
            anchors.append((X, self.debiased(kind, X, T[0], a, rot)))
        if not anchors:
            raise ValidationError("move_hinges needs target points of a class the atom has "
                                  f"(atom {a}: {self.hq_hits[a].shape[0]} hits, "
                                  f"{self.hq_free[a].shape[0]} free points)")
        if bad:
            warnings.warn(f"move_hinges: {bad} coupling(s) did not converge at eps "
                          f"{self.eps[0]:.3g} (free points: {self.eps[1]:.3g}) "
                          f"{UNITS[c.eps_units]}; increase coupling.hq_max_iter or "
                          "hq_eps, or raise hq_tol", ConvergenceWarning, stacklevel=3)
        return np.vstack([x for x, _ in anchors]), np.vstack([t for _, t in anchors])

    def warning(self) -> str | None:
        """What to tell the user about unconverged couplings (None: nothing)."""
        if not self.n_unconverged:
            return None
        c = self.config
        return (f"{self.n_unconverged} high-quality Sinkhorn solves did not converge to "
                f"coupling.hq_tol={c.hq_tol:g} (free-point solves: coupling.hq_free_tol="
                f"{c.hq_free_tol:g}) in coupling.hq_max_iter={c.hq_max_iter} at "
                f"eps {self.eps[0]:.3g} (free points: {self.eps[1]:.3g}) "
                f"{UNITS[c.eps_units]}; increase hq_max_iter, or hq_eps (a larger "
                "number, e.g. twice this), or raise hq_tol")
