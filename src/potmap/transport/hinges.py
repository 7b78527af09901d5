"""Step 4 of parameter transport: the atom's hinges moved onto the target, weights carried.

:class:`HingeMapper`, built from a :class:`~potmap.transport.config.HingeMapConfig`, moves a
sector's (rotated, normalised) atom hinges by the out-of-sample map of the coupling's
barycentric displacements (:mod:`potmap.transport.displacement`), keeps those a transported
sample anchors, and carries each kernel's width and weight distribution along, the weight
means optionally shrunk by how well the sector matched (:mod:`potmap.transport.calibrate`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..features import DEFAULT_CUTOFF
from .atoms import AtomDictionary
from .calibrate import shrink_factor, wall_support
from .config import HingeMapConfig
from .displacement import knn_displacement, nearest_displacement

__all__ = ["HingeMapper"]


class HingeMapper:
    """Step 4: hinges moved by the transported samples, weights carried.

    Parameters
    ----------
    config : HingeMapConfig
    atoms : AtomDictionary

    Examples
    --------
    >>> from potmap.transport.config import HingeMapConfig
    >>> m = HingeMapper(HingeMapConfig(anchor_radius=None), atoms)     # doctest: +SKIP
    >>> H, keep = m.move(atoms[0].hinges, atoms[0].hits, atoms[0].hits)  # doctest: +SKIP
    """

    def __init__(self, config: HingeMapConfig, atoms: AtomDictionary) -> None:
        config.check()
        self.config = config
        self.atoms = atoms
        self._tau: dict[int, float] = {}

    def move(self, H: np.ndarray, Xs: np.ndarray, Ts: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """The (rotated, normalised) hinges ``H`` moved by the out-of-sample map of the
        transported samples ``Xs -> Ts``, and which of them lie within ``anchor_radius``
        metres of a sample."""
        c = self.config
        tree = cKDTree(Xs)
        move = nearest_displacement if c.oos_map == "ferradans" else knn_displacement
        Hm = move(H, Xs, Ts, tree=tree)
        keep = np.ones(H.shape[0], dtype=bool)
        if c.anchor_radius is not None:
            dist, _ = tree.query(H, k=1)
            keep = dist * self.atoms.scale_m <= c.anchor_radius
        return Hm, keep

    def weights(self, a: int, keep: np.ndarray, hinges_m: np.ndarray, scan_hits: np.ndarray,
                sector_world: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """The weight means atom ``a``'s kept kernels carry (at their world hinges
        ``hinges_m``), shrunk as ``calibrate`` says."""
        atom = self.atoms[a]
        wm = atom.weight_mean[keep]
        cal = self.config.calibrate
        if not keep.any() or cal is None:
            return wm
        if cal in ("walls", "both"):
            wm = wm * wall_support(hinges_m, atom.gammas[keep], wm, scan_hits)
        if cal in ("self", "both"):
            # a weight is as good as its sector's match (calibrate.py)
            tau = shrink_factor(hinges_m, atom.gammas[keep], wm, DEFAULT_CUTOFF,
                                hits=sector_world[0], free=sector_world[1],
                                variances=atom.weight_var[keep])
            wm = wm * min(1.0, tau / self._tau_self(a))
        return wm

    def _tau_self(self, a: int) -> float:
        """The shrink factor of atom ``a`` on its own source points (calibrate.py): how well
        a perfect match can do with these kernels; a target sector is judged against it."""
        if a not in self._tau:
            at = self.atoms[a]
            ls = at.scale_m
            t = shrink_factor(at.hinges * ls, at.gammas, at.weight_mean, DEFAULT_CUTOFF,
                              hits=at.hits * ls, free=at.free * ls, variances=at.weight_var)
            self._tau[a] = max(t, 0.1)
        return self._tau[a]
