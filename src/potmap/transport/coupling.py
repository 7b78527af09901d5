"""Steps 3 and 4 of parameter transport: the high-quality couplings and the hinge map.

:class:`_CouplingSteps` is the part of :class:`potmap.transport.ParameterTransport` that solves
the high-quality couplings of an atom onto a target sector (hits, and free points), debiases
their barycentric maps by the atom's self-map, and moves the atom's hinges by the
out-of-sample map (:meth:`_CouplingSteps.move_hinges` does both for one atom and target). The
pipeline is described in :mod:`potmap.transport.transfer`; the settings in
:class:`~potmap.transport.config.CouplingConfig` and
:class:`~potmap.transport.config.HingeMapConfig`.

Units: the couplings' cost is the squared distance in metres (the normalised points times
``scale_m``), and eps is in m^2 (``eps_units="m2"``); settings of earlier releases
(``eps_units="max-cost"``) divide each problem's cost by its largest entry instead.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import cKDTree

from .._validation import check_int, check_points
from ..errors import ConvergenceWarning, ValidationError
from .mapping import knn_displacement, nearest_displacement
from .ranking import _pad, _subsample
from .sinkhorn import sinkhorn_points

#: how a warning names the eps units
_UNITS = {"m2": "m^2", "max-cost": "of each problem's largest cost"}


class _CouplingSteps:
    """High-quality couplings and hinge maps of :class:`~potmap.transport.ParameterTransport`
    (a mixin: it reads the transport's validated settings ``_p``, ``_cost_norm``, ``_bank``,
    ``_rot`` and ``atoms``)."""

    def _solve_hq(self, src: list[np.ndarray], tgt: list[np.ndarray], eps: float, tol: float,
                  dtype=None) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, int]:
        """High-quality solves (one batch): barycentric images of every source sample,
        converged flags, marginal errors and iterations. ``eps`` is in the transport's eps
        units: m^2 of the squared distance in metres (``cost_norm = 1 / scale_m^2`` on the
        normalised points), or a fraction of each problem's largest cost (``"max-cost"``)."""
        Xp, wx = _pad(src)
        Yp, wy = _pad(tgt)
        res = sinkhorn_points(Xp, Yp, wx, wy, eps=eps, cost_norm=self._cost_norm,
                              max_iter=self._p["hq_max_iter"], tol=tol,
                              eps_scaling=True, eps_decay=0.25, iters_per_level=100,
                              level_tol=1e-3, dtype=self._p["dtype"] if dtype is None else dtype,
                              warn=False)
        T = res.barycentric_map().double().numpy()
        return ([T[j, : src[j].shape[0]] for j in range(len(src))], res.converged.numpy(),
                res.marginal_error.double().numpy(), res.n_iter)

    def _debiased(self, kind: str, X: np.ndarray, T: np.ndarray, atom: int, rot: int
                  ) -> np.ndarray:
        """The barycentric images ``T`` of the rotated atom samples ``X``, debiased (when
        ``debias``) to ``X + T_st(X) - T_ss(X)``: an identical target moves nothing."""
        p = self._p
        if not p["debias"]:
            return T
        eps, tol, dt = ((p["hq_eps"], p["hq_tol"], None) if kind == "hits" else
                        (p["hq_free_eps"], p["hq_free_tol"], p["rank_dtype"]))
        own = self._bank.self_map(kind, atom, self._solve_hq, eps, tol, dt)
        return X + T - self._bank.rotate(own, rot)

    def _hinge_map(self, H: np.ndarray, Xs: np.ndarray, Ts: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Step 4 for one sector: the (rotated, normalised) hinges ``H`` moved by the
        out-of-sample map of the transported samples ``Xs -> Ts``, and which of them lie
        within ``anchor_radius`` of a sample."""
        p = self._p
        tree = cKDTree(Xs)
        move = nearest_displacement if p["oos_map"] == "ferradans" else knn_displacement
        Hm = move(H, Xs, Ts, tree=tree)
        keep = np.ones(H.shape[0], dtype=bool)
        if p["anchor_radius"] is not None:
            dist, _ = tree.query(H, k=1)
            keep = dist * self.atoms.scale_m <= p["anchor_radius"]
        return Hm, keep

    def move_hinges(self, atom: int, hits, free=None) -> tuple[np.ndarray, np.ndarray]:
        """Atom ``atom``'s hinges moved onto target points, as a sector's transport moves them
        (steps 3 and 4: the hit and free-point couplings, debiased, and the out-of-sample map).

        ``hits`` and ``free`` (``(n, 2)``, metres) are in the atom's own frame: its points are
        ``atom.hits * atom.scale_m`` there (origin at their centroid, x along the middle of
        the sector). Returns the moved hinges ``(k, 2)`` in that frame (metres) and which are
        within ``anchor_radius`` of a transported sample (the ones a transfer keeps). A
        coupling that does not converge emits :class:`~potmap.errors.ConvergenceWarning`.

        Examples
        --------
        >>> pt = ParameterTransport(atoms).prepare()                   # doctest: +SKIP
        >>> a = atoms[0]; shift = np.array([0.3, 0.0])                 # doctest: +SKIP
        >>> H, keep = pt.move_hinges(0, a.hits * a.scale_m + shift,
        ...                          a.free * a.scale_m + shift)        # doctest: +SKIP
        """
        if not hasattr(self, "_agg"):
            self._setup()
        p, bank, ls = self._p, self._bank, self.atoms.scale_m
        a = check_int("atom", atom, minimum=0)
        if a >= len(self.atoms):
            raise ValidationError(f"atom must be in [0, {len(self.atoms)}), got {atom!r}")
        Y = {k: check_points(k, np.zeros((0, 2)) if v is None else v) / ls
             for k, v in (("hits", hits), ("free", free))}
        r = (len(self._rot) - 1) // 2  # rotation 0 (default_rotations)
        anchors, bad = [], 0
        with self._torch_scope():
            for kind, X, n, eps, tol, dt in (
                    ("hits", bank.hq_hits[a], p["hq_samples"], p["hq_eps"], p["hq_tol"], None),
                    ("free_small", bank.hq_free_small[a], p["hq_free_samples"],
                     p["hq_free_eps"], p["hq_free_tol"], p["rank_dtype"])):
                Yk = Y["hits" if kind == "hits" else "free"]
                if (not X.shape[0] or not Yk.shape[0]
                        or kind != "hits" and anchors and p["oos_points"] == "hits"):
                    continue
                T, conv, _, _ = self._solve_hq([X], [_subsample(Yk, n)], eps, tol, dt)
                bad += int((~conv).sum())
                anchors.append((X, self._debiased(kind, X, T[0], a, r)))
        if not anchors:
            raise ValidationError("move_hinges needs target points of a class the atom has "
                                  f"(atom {a}: {bank.hq_hits[a].shape[0]} hits, "
                                  f"{bank.hq_free_small[a].shape[0]} free points)")
        if bad:
            warnings.warn(f"move_hinges: {bad} coupling(s) did not converge at eps "
                          f"{p['hq_eps']:.3g} (free points: {p['hq_free_eps']:.3g}) "
                          f"{_UNITS[p['eps_units']]}; increase coupling.hq_max_iter or "
                          "hq_eps, or raise hq_tol", ConvergenceWarning, stacklevel=2)
        Xs, Ts = np.vstack([x for x, _ in anchors]), np.vstack([t for _, t in anchors])
        H = self.atoms[a].hinges
        if not H.shape[0]:
            return np.zeros((0, 2)), np.zeros(0, dtype=bool)
        Hm, keep = self._hinge_map(H, Xs, Ts)
        return Hm * ls, keep
