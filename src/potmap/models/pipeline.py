"""The mapping pipeline: one scan-by-scan ``partial_fit`` loop for every sequential estimator.

:func:`map_scans` feeds an estimator a sequence of scans, in order, once:

* a **point estimator** (``partial_fit(X, y)``: BHM, the kNN floor) gets each scan's labelled
  points, sampled by :func:`potmap.data.scan_to_points` with one generator for the whole
  sequence (seeded by ``random_state``, by default the estimator's own);
* a **scan estimator** (``partial_fit(scan)`` or ``partial_fit(scan, scan_index)``: OctoMap,
  :class:`potmap.transport.ParameterTransport`) gets the scan itself, with its index when it
  takes one;
* labelled points (:class:`~potmap.data.points.LabelledPoints`) are fed to a point estimator
  one scan id at a time, in increasing order of the id.

It is a front of :func:`potmap.models.driver.drive`, the one loop over a scan stream, for a
fit to the end (no checkpoint); plans with checkpoints (fit, score, fit on) are driven by the
same loop from :func:`potmap.evaluation.runner.evaluate`. It lives in the models layer, below
the transport, so that every layer that fits a map can use it, and imports no estimator.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable
from typing import Any

from .._validation import check_random_state
from ..data.points import LabelledPoints
from ..data.sampling import check_has_returns, check_sampling
from ..data.scan import Scan
from ..errors import ValidationError
from .driver import ScanStream, drive

__all__ = ["map_scans", "takes_points"]


def takes_points(estimator: Any) -> bool:
    """Whether ``estimator.partial_fit`` takes labelled points ``(X, y)`` rather than a scan.

    Examples
    --------
    >>> from potmap.models import BayesianHilbertMap
    >>> takes_points(BayesianHilbertMap())
    True
    """
    fit = getattr(estimator, "partial_fit", None)
    if not callable(fit):
        raise ValidationError(f"estimator must have a partial_fit method (a sequential "
                              f"model), got a {type(estimator).__name__}")
    return "y" in inspect.signature(fit).parameters


def map_scans(estimator, scans: Iterable[Scan] | LabelledPoints, *,
              free_density: float | None = None, margin: float | None = None,
              free_range: float | None = None, random_state=None,
              progress: Callable[[int, int], None] | None = None):
    """Fit ``estimator`` on ``scans``, one ``partial_fit`` per scan, in order.

    Parameters
    ----------
    estimator : a sequential model
        Anything with ``partial_fit(X, y)`` (point estimators) or ``partial_fit(scan)`` /
        ``partial_fit(scan, scan_index)`` (scan estimators); see the module docstring.
    scans : ScanSequence, iterable of Scan, or LabelledPoints
        Labelled points are grouped by their scan id (point estimators only).
    free_density, margin : float, optional
        Beam sampling of a point estimator's scans (defaults of :mod:`potmap.data.sampling`).
    free_range : float, optional
        Free length credited to a beam with no return (default: the scan's reach, the 90 %
        quantile of its hit ranges; at most the scan's ``max_range``; 0 drops such beams), as
        in :func:`potmap.data.scan_to_points`.
        Scan estimators and labelled points have nothing to sample: giving any of these three
        is an error (OctoMap has its own ``free_range``).
    random_state : None, int or numpy Generator, optional
        Seeds the beam sampling (one generator for the whole sequence); default the
        estimator's ``random_state``. Unused by scan estimators and labelled points.
    progress : callable, optional
        ``progress(done, total)`` after each scan (or scan id), e.g. for a progress bar.

    Returns
    -------
    estimator
        The same object, fitted.

    Raises
    ------
    ValidationError
        For an estimator without ``partial_fit``, sampling options it cannot use, labelled
        points given to a scan estimator, or something that is not scans.

    Examples
    --------
    >>> from potmap.models import BayesianHilbertMap
    >>> from potmap.sim import simulate
    >>> scans = simulate("indoor", n_scans=3, seed=0)
    >>> m = map_scans(BayesianHilbertMap(area=scans.bounds()), scans, random_state=0)
    >>> m.n_scans_
    3
    """
    points = takes_points(estimator)
    sampling = {k: v for k, v in (("free_density", free_density), ("margin", margin),
                                  ("free_range", free_range)) if v is not None}
    if isinstance(scans, LabelledPoints):
        if not points:
            raise ValidationError(f"scans must be scans for {type(estimator).__name__} (its "
                                  "partial_fit takes a scan), got LabelledPoints")
        if sampling:
            raise ValidationError(f"{sorted(sampling)} must be None for labelled points "
                                  f"(they are sampled already), got {sampling}")
        drive(estimator, ScanStream.of_points(scans), progress=progress)
        return estimator
    if not points and sampling:
        raise ValidationError(
            f"{sorted(sampling)} must be None for {type(estimator).__name__}, which takes "
            f"whole scans (set its own parameters instead), got {sampling}")
    if not hasattr(scans, "__len__"):
        scans = list(scans)
    if points:
        check_random_state(getattr(estimator, "random_state", None)
                           if random_state is None else random_state)
        _, _, fr = check_sampling(free_density, margin, free_range)
        if all(isinstance(s, Scan) for s in scans):
            check_has_returns(scans, fr)
    drive(estimator, scans, progress=progress, free_density=free_density, margin=margin,
          free_range=free_range, random_state=random_state)
    return estimator
