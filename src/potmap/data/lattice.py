"""The prior variance of a hinge lattice's untouched hinges, as plain data.

A Bayesian Hilbert Map's lattice has hinges that no data reached: their weights are still at
the prior ``N(0, prior_var)``. They add nothing to the logit's mean but ``prior_var *
phi(x, h)^2`` each to its variance, which is what keeps the map uncertain away from the data.
Storing them as kernels costs one kernel each (most of a large map's lattice); a
:class:`LatticePrior` carries them at once, as the lattice's geometry, one prior variance and a
mask of the touched hinges (whose weights the map holds as ordinary kernels). A
:class:`potmap.models.KernelMap` adds

    Var_untouched(x) = prior_var * sum_{h untouched} phi(x, h)^2

to the variance of its logit for each of its ``lattices`` (the mean is unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ValidationError

__all__ = ["LatticePrior", "lattices_from_file", "lattices_to_file"]


@dataclass(frozen=True, eq=False)
class LatticePrior:
    """A regular hinge lattice whose untouched hinges have weights ``N(0, prior_var)``.

    Parameters
    ----------
    origin : (float, float)
        Position of hinge ``(0, 0)`` in metres; hinge ``(i, j)`` is at ``origin + (i, j) *
        spacing`` (the convention of :class:`potmap.features.HingeGrid`).
    spacing : float
        Distance between neighbouring hinges, > 0.
    shape : (int, int)
        Hinges along x and y, each >= 1.
    gamma : float
        Precision of every kernel of the lattice, > 0.
    prior_var : float
        Variance of an untouched hinge's weight, > 0.
    touched : (shape[0] * shape[1],) bool array
        True for the hinges (flat index ``i * shape[1] + j``) that are *not* at the prior; they
        contribute nothing here (the map holds them as kernels).
    unbounded : bool, default False
        The lattice is a window of an infinite one: every hinge outside the window is
        untouched too and adds its prior variance (:meth:`HingeGrid.exterior_sq
        <potmap.features.HingeGrid.exterior_sq>`), so a map far from its data returns to the
        prior instead of to a variance of 0. Maps potmap fits set it; False reads files that
        predate it.

    Examples
    --------
    >>> lp = LatticePrior((0.0, 0.0), 1.0, (3, 2), 2.0, 30.0, [True, False, False, False,
    ...                                                         False, False])
    >>> lp.n_hinges, lp.n_untouched
    (6, 5)
    >>> lp.untouched_hinges()[:2].tolist()
    [[0.0, 1.0], [1.0, 0.0]]
    """

    origin: tuple[float, float]
    spacing: float
    shape: tuple[int, int]
    gamma: float
    prior_var: float
    touched: np.ndarray
    unbounded: bool = False

    def __post_init__(self) -> None:
        o = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if o.shape != (2,) or not np.isfinite(o).all():
            raise ValidationError(f"origin must be two finite numbers, got {self.origin!r}")
        for name in ("spacing", "gamma", "prior_var"):
            v = getattr(self, name)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise ValidationError(f"{name} must be a finite number > 0, got {v!r}") from None
            if not (np.isfinite(fv) and fv > 0):
                raise ValidationError(f"{name} must be a finite number > 0, got {v!r}")
            object.__setattr__(self, name, fv)
        s = np.asarray(self.shape).reshape(-1)
        if (s.shape != (2,) or not np.issubdtype(s.dtype, np.integer) or (s < 1).any()):
            raise ValidationError(f"shape must be two integers >= 1, got {self.shape!r}")
        t = np.asarray(self.touched)
        if t.dtype != bool:
            raise ValidationError(f"touched must be a bool array, got dtype {t.dtype}")
        t = t.reshape(-1)
        if t.shape != (int(s[0]) * int(s[1]),):
            raise ValidationError(f"touched must have shape ({int(s[0]) * int(s[1])},) (one flag "
                                  f"per hinge of the {int(s[0])} x {int(s[1])} lattice), got "
                                  f"{t.shape}")
        object.__setattr__(self, "origin", (float(o[0]), float(o[1])))
        object.__setattr__(self, "shape", (int(s[0]), int(s[1])))
        object.__setattr__(self, "touched", t)
        if not isinstance(self.unbounded, (bool, np.bool_)):
            raise ValidationError(f"unbounded must be True or False, got {self.unbounded!r}")
        object.__setattr__(self, "unbounded", bool(self.unbounded))

    @property
    def n_hinges(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def n_untouched(self) -> int:
        return int(self.n_hinges - np.count_nonzero(self.touched))

    def hinges(self) -> np.ndarray:
        """All hinge coordinates ``(n_hinges, 2)`` in flat-index order."""
        i, j = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        return np.column_stack([self.origin[0] + i.ravel() * self.spacing,
                                self.origin[1] + j.ravel() * self.spacing])

    def untouched_hinges(self) -> np.ndarray:
        """Coordinates ``(n_untouched, 2)`` of the hinges at the prior."""
        return self.hinges()[~self.touched]

    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the lattice's hinges."""
        x0, y0 = self.origin
        return (x0, y0, x0 + (self.shape[0] - 1) * self.spacing,
                y0 + (self.shape[1] - 1) * self.spacing)


def lattices_to_file(lattices, prefix: str) -> tuple[list[dict], dict[str, np.ndarray]]:
    """The JSON metadata and arrays of ``lattices`` for a versioned npz file.

    The touched masks are stored bit-packed (``np.packbits``) as ``<prefix><k>__touched``.

    Examples
    --------
    >>> lp = LatticePrior((0.0, 0.0), 1.0, (2, 2), 2.0, 30.0, np.array([1, 0, 0, 1], bool))
    >>> meta, arrays = lattices_to_file([lp], "lattice")
    >>> back = lattices_from_file(meta, arrays, "lattice")
    >>> back[0].touched.tolist()
    [True, False, False, True]
    """
    meta, arrays = [], {}
    for k, lp in enumerate(lattices):
        meta.append({"origin": list(lp.origin), "spacing": lp.spacing, "shape": list(lp.shape),
                     "gamma": lp.gamma, "prior_var": lp.prior_var, "unbounded": lp.unbounded})
        arrays[f"{prefix}{k}__touched"] = np.packbits(lp.touched)
    return meta, arrays


def lattices_from_file(meta: Any, arrays: dict[str, np.ndarray], prefix: str
                       ) -> tuple[LatticePrior, ...]:
    """The lattices that :func:`lattices_to_file` wrote (``KeyError``/``ValueError`` when the
    entries are missing or bad; the loaders turn them into a ``FileFormatError``)."""
    if not isinstance(meta, list):
        raise ValueError(f"the lattice metadata must be a list, got {type(meta).__name__}")
    out = []
    for k, d in enumerate(meta):
        shape = tuple(int(v) for v in d["shape"])
        n = shape[0] * shape[1]
        packed = np.asarray(arrays[f"{prefix}{k}__touched"])
        if packed.dtype != np.uint8 or packed.shape != ((n + 7) // 8,):
            raise ValueError(f"{prefix}{k}__touched must hold {n} packed flags")
        touched = np.unpackbits(packed, count=n).astype(bool)
        out.append(LatticePrior(tuple(d["origin"]), d["spacing"], shape, d["gamma"],
                                d["prior_var"], touched, bool(d.get("unbounded", False))))
    return tuple(out)
