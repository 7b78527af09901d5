"""The eps of the high-quality couplings and its units.

The couplings' cost is the squared distance in metres, so their eps is in m^2
(``eps_units="m2"``); ``"auto"`` ties it to the width of the kernels the transport moves
(:func:`auto_eps`). Settings of earlier releases gave eps as a fraction of each problem's
largest cost (``"max-cost"``, :data:`LEGACY_HQ_EPS`). Used by
:class:`~potmap.transport.config.CouplingConfig`.
"""

from __future__ import annotations

import numpy as np

from .._validation import check_positive
from ..errors import ValidationError

__all__ = ["AUTO_EPS_FACTOR", "EPS_UNITS", "LEGACY_HQ_EPS", "auto_eps"]

#: ``hq_eps="auto"``: eps = (AUTO_EPS_FACTOR x the dictionary's median kernel lengthscale)^2
#: in m^2 (:meth:`CouplingConfig.eps_for`; chosen on the dev logs, ``docs/transport.md``)
AUTO_EPS_FACTOR = 1.0
#: the units of the coupling eps: squared metres, or (files of earlier releases) a fraction of
#: each problem's largest squared distance
EPS_UNITS = ("m2", "max-cost")
#: the relative ``hq_eps`` default of earlier releases (``eps_units="max-cost"``)
LEGACY_HQ_EPS = 2e-3


def auto_eps(lengthscale_m: float, factor: float = AUTO_EPS_FACTOR) -> float:
    """The coupling eps (m^2) of ``hq_eps="auto"`` for kernels of median lengthscale
    ``lengthscale_m`` metres: ``(factor * lengthscale_m) ** 2``.

    Examples
    --------
    >>> round(auto_eps(0.2, factor=2.0), 6)
    0.16
    """
    ls = check_positive("lengthscale_m", lengthscale_m)
    return (check_positive("factor", factor) * ls) ** 2


def _check_eps_value(name: str, value, units: str, *, auto: bool = True) -> float | str:
    """``value`` checked: "auto" (m2 units only) or a finite number > 0."""
    allowed = ("'auto' or " if units == "m2" else "") + "a finite number > 0"
    what = "squared metres" if units == "m2" else "a fraction of each problem's largest cost"
    if isinstance(value, str) and value == "auto" and units == "m2" and auto:
        return "auto"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise ValidationError(f"{name} must be {allowed} ({what}, eps_units={units!r}), got "
                              f"{value!r}")
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ValidationError(f"{name} must be {allowed} ({what}, eps_units={units!r}), got "
                              f"{value!r}")
    return v
