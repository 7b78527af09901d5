"""Beams to labelled points.

Each returned beam (range below ``max_range``) gives its end point as an occupied point
(label 1). Free points (label 0) are sampled along each beam: ``n = round(L * free_density)``
(at least one for a beam of positive length) at fractions ``U[margin, 1 - margin]`` of the
free length ``L``. For a returned beam ``L`` is its range; for a beam with no return it is
``free_range`` and the beam gives free points only. Free points are never placed closer than
``margin * L`` to the hit, so they do not land on the obstacle surface.

A beam with no return (REP 117's ``+inf``, or a reading at ``max_range``) says only that
nothing reflected the beam: indoors that is mostly glass, an open door or a dropout, not
``max_range`` metres of verified free space. By default (``free_range=None``) such a beam is
credited free up to the scan's own reach, :func:`no_return_cap`: the
``NO_RETURN_QUANTILE`` (90 %) quantile of the ranges of the scan's returned beams, so an
office scan credits a few metres and an outdoor one tens of metres. A number overrides it
(clamped to the scan's ``max_range``; ``inf`` credits the whole ``max_range``); 0 drops such
beams.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .._validation import check_positive, check_random_state
from ..errors import ValidationError
from .points import LabelledPoints
from .scan import NO_RETURN_QUANTILE, Scan

__all__ = ["scan_to_points", "scans_to_points", "check_sampling", "no_return_cap",
           "check_has_returns",
           "free_length", "DEFAULT_FREE_DENSITY", "DEFAULT_MARGIN", "NO_RETURN_QUANTILE"]

#: free points per metre of beam (chosen by measurement, see docs/defaults.md)
DEFAULT_FREE_DENSITY = 0.5
#: fraction of a beam's length left out at each end when sampling free points
DEFAULT_MARGIN = 0.05


def no_return_cap(scan: Scan) -> float:
    """The free length credited by default to a beam of ``scan`` without a return.

    The ``NO_RETURN_QUANTILE`` quantile of the ranges of the scan's returned beams (its own
    reach), never more than its ``max_range``; 0 for a scan without a single return (nothing
    verifies any free space there).

    Examples
    --------
    >>> import numpy as np
    >>> from potmap.data import Scan
    >>> s = Scan([0, 0, 0], np.linspace(-1, 1, 11), [1.0] * 5 + [80.0] + [3.0] * 5, max_range=80)
    >>> round(no_return_cap(s), 2)
    3.0
    """
    return scan.reach()


def check_has_returns(scans: Iterable[Scan], free_range: float | None = None) -> None:
    """A ``ValidationError`` when no beam of ``scans`` has a return and ``free_range`` is the
    default: no hit and, with free space credited only up to the scans' own reach, no free
    point either; nothing to map.

    Examples
    --------
    >>> import numpy as np
    >>> from potmap.data import Scan
    >>> s = Scan([0, 0, 0], np.linspace(-1, 1, 5), np.full(5, 30.0), max_range=30)
    >>> check_has_returns([s])
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: every beam of the 1 scans has no return: nothing to map (a beam without a return is credited free only up to its scan's returns; give free_range to credit such beams anyway)
    """
    if free_range is not None:
        return
    n = 0
    for s in scans:
        n += 1
        if s.returned.any():
            return
    if n:
        raise ValidationError(
            f"every beam of the {n} scans has no return: nothing to map (a beam without a "
            "return is credited free only up to its scan's returns; give free_range to credit "
            "such beams anyway)")


def free_length(scan: Scan, free_range: float | None) -> float:
    """The free length of a beam of ``scan`` without a return: ``free_range`` clamped to
    the scan's ``max_range``, or :func:`no_return_cap` when it is None."""
    if free_range is None:
        return no_return_cap(scan)
    return float(min(free_range, scan.max_range))


def check_sampling(free_density: float | None = None, margin: float | None = None,
                   free_range: float | None = None) -> tuple[float, float, float | None]:
    """The beam-sampling options as floats, or a ``ValidationError`` naming the bad one.

    ``free_density`` > 0, ``margin`` in [0, 0.5) (None: the module's defaults), ``free_range``
    None (each scan's :func:`no_return_cap`) or >= 0 (``inf`` is allowed: it is capped at each
    scan's ``max_range``, as every value above it is).

    Examples
    --------
    >>> check_sampling(1, None, None)
    (1.0, 0.05, None)
    """
    if free_density is None:
        free_density = DEFAULT_FREE_DENSITY
    if margin is None:
        margin = DEFAULT_MARGIN
    free_density = check_positive("free_density", free_density)
    try:
        m = float(margin)
    except (TypeError, ValueError):
        raise ValidationError(f"margin must be a number in [0, 0.5), got {margin!r}") from None
    if not 0.0 <= m < 0.5:
        raise ValidationError(f"margin must be in [0, 0.5), got {margin!r}")
    if free_range is not None:
        free_range = check_positive("free_range", free_range, strict=False, allow_inf=True)
    return free_density, m, free_range


def scan_to_points(
    scan: Scan,
    *,
    free_density: float = DEFAULT_FREE_DENSITY,
    margin: float = DEFAULT_MARGIN,
    free_range: float | None = None,
    scan_index: int = 0,
    beams: np.ndarray | None = None,
    random_state=None,
) -> LabelledPoints:
    """Labelled points of one scan (hits and free samples), vectorised over beams.

    Parameters
    ----------
    scan : Scan
    free_density : float
        Free points per metre of beam, > 0.
    margin : float
        Fraction in [0, 0.5) of each beam left out at both ends when sampling free points.
    free_range : float, optional
        Length of free space credited to a beam with no return (default
        :func:`no_return_cap`, the scan's own reach; never more than ``scan.max_range``); 0
        drops such beams.
    scan_index : int
        Value stored in ``LabelledPoints.scan``.
    beams : ndarray of int, optional
        Only these beam indices are used (the others are skipped).
    random_state : None, int or Generator

    Examples
    --------
    >>> import numpy as np
    >>> from potmap.data import Scan
    >>> s = Scan([0, 0, 0], np.linspace(-1, 1, 90), np.full(90, 4.0), max_range=10)
    >>> pts = scan_to_points(s, free_density=1.0, random_state=0)
    >>> pts.n_occupied, pts.n_free
    (90, 360)
    """
    free_density, margin, free_range = check_sampling(free_density, margin, free_range)
    free_range = free_length(scan, free_range)
    rng = check_random_state(random_state)

    idx = np.arange(scan.n_beams) if beams is None else np.asarray(beams, dtype=np.int64)
    r = scan.ranges[idx]
    hit = (r < scan.max_range) & (r > 0)
    length = np.where(hit, r, free_range)
    cos = np.cos(scan.angles[idx] + scan.pose[2])
    sin = np.sin(scan.angles[idx] + scan.pose[2])
    x0, y0 = scan.pose[0], scan.pose[1]

    n_free = np.where(length > 0, np.maximum(1, np.rint(length * free_density)), 0).astype(np.int64)
    total = int(n_free.sum())
    rep = np.repeat(np.arange(idx.size), n_free)
    frac = rng.uniform(margin, 1.0 - margin, size=total)
    dist = frac * length[rep]
    free_xy = np.column_stack([x0 + dist * cos[rep], y0 + dist * sin[rep]])

    hr = r[hit]
    hit_xy = np.column_stack([x0 + hr * cos[hit], y0 + hr * sin[hit]])

    X = np.concatenate([hit_xy, free_xy])
    y = np.concatenate([np.ones(hit_xy.shape[0], np.int8), np.zeros(total, np.int8)])
    beam = np.concatenate([idx[hit], idx[rep]])
    scan_col = np.full(X.shape[0], int(scan_index), dtype=np.int64)
    return LabelledPoints(X, y, scan_col, beam)


def scans_to_points(
    scans: Iterable[Scan],
    *,
    free_density: float = DEFAULT_FREE_DENSITY,
    margin: float = DEFAULT_MARGIN,
    free_range: float | None = None,
    scan_indices: Iterable[int] | None = None,
    random_state=None,
) -> LabelledPoints:
    """Concatenated labelled points of many scans (see :func:`scan_to_points`)."""
    rng = check_random_state(random_state)
    scans = list(scans)
    ids = list(range(len(scans))) if scan_indices is None else [int(i) for i in scan_indices]
    parts = [
        scan_to_points(s, free_density=free_density, margin=margin, free_range=free_range,
                       scan_index=i, random_state=rng)
        for s, i in zip(scans, ids, strict=True)
    ]
    return LabelledPoints.concatenate(parts)
