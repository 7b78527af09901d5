"""Occupancy models: Bayesian Hilbert Maps, kernel maps and baselines."""

from .bhm import BayesianHilbertMap, jj_lambda
from .kernel_map import KernelMap
from .octomap import OctoMapBaseline

__all__ = ["BayesianHilbertMap", "KernelMap", "OctoMapBaseline", "jj_lambda"]


def load_model(path):
    """Load any potmap model file (BHM or kernel map), checking its kind and version.

    Examples
    --------
    >>> model = load_model("map.npz")  # doctest: +SKIP
    """
    from ..errors import FileFormatError
    from ..io.atomic import read_header

    header = read_header(path)
    kind = None if header is None else header.get("kind")
    if kind == "bhm":
        return BayesianHilbertMap.load(path)
    if kind == "kernel-map":
        return KernelMap.load(path)
    if kind in ("abhm", "abhm-tiled"):
        from .abhm import load

        return load(path)
    raise FileFormatError(
        f"{path}: not a potmap model file (kind {kind!r}); expected a 'bhm', 'abhm', 'abhm-tiled' or 'kernel-map' file")


__all__ += ["load_model"]
