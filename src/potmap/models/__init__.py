"""Occupancy models: Bayesian Hilbert Maps, kernel maps and baselines."""

from .bhm import BayesianHilbertMap, jj_lambda
from .kernel_map import KernelMap
from .octomap import OctoMapBaseline
from .pipeline import map_scans

__all__ = ["BayesianHilbertMap", "KernelMap", "OctoMapBaseline", "jj_lambda", "map_scans"]


def load_model(path):
    """Load any potmap model file (BHM or kernel map), checking its kind and version.

    Examples
    --------
    >>> model = load_model("map.npz")  # doctest: +SKIP
    """
    from pathlib import Path

    from ..errors import FileFormatError
    from ..io.atomic import _foreign, _read_npz, read_header

    path = Path(path)
    header = read_header(path)
    what = "a 'bhm', 'abhm', 'abhm-tiled' or 'kernel-map' file"
    if header is None:  # say why: missing, a folder, not an npz, a bad header, ...
        try:
            header, _ = _read_npz(path, what)
        except FileFormatError as exc:
            reason = str(exc).removeprefix(f"{path}: ").split("; expected")[0]
            reason = reason.split(" (expected")[0]
            raise FileFormatError(f"{path}: not a potmap model file ({reason}); expected "
                                  f"{what}") from None
    kind = None if header is None else header.get("kind")
    if kind == "bhm":
        return BayesianHilbertMap.load(path)
    if kind == "kernel-map":
        return KernelMap.load(path)
    if kind in ("abhm", "abhm-tiled"):
        from .abhm import load

        return load(path)
    holds = (f"a potmap {kind!r} file" if header is not None
             else f"an npz without a potmap '__format__' header{_foreign(path)}")
    raise FileFormatError(f"{path}: {holds}, not a potmap model file; expected {what}")


__all__ += ["load_model"]
