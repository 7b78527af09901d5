"""CARLA Town 1 / Town 2 files from the RSS 2020 POT paper (Tompkins, Senanayake, Ramos).

Two kinds of npz file, told apart by their keys:

* **Kernel parameter files** (``carla2d_full_auto.npz``, ``..._SPARSE3a.npz``): learned BHM
  kernels, ``qhinge_mean (M, 2)`` centres, ``qgamma_mean_forward (1, M)`` RBF precisions
  (``phi_m(x) = exp(-gamma_m |x - h_m|^2)``), ``qw_mean (M, 1)`` / ``qw_var (M, 1)`` weight
  posterior, and optionally ``t_transfer_idxs (M,)``. They load as
  :class:`~potmap.data.kernels.KernelParams` (plain data) with bias 0 (the authors' model has
  none) and ``extra={"time": t_transfer_idxs}`` when present;
  ``potmap.models.KernelMap.from_params(params)`` is the model that predicts with them.
* **Test sets** (``carla2dtown*fullauto_test2k.npz``): ``X_test (n, 3)`` columns ``t, x, y`` and
  ``Y_test (n,)`` 0/1 labels. They load as :class:`~potmap.data.points.LabelledPoints`. These
  files also hold ``X_train``, ``Y_train``, ``train_poses``, ``test_poses`` as pickled ``None``
  object arrays; files are always opened with ``allow_pickle=False`` and only the numeric keys
  are read.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..data.kernels import KernelParams
from ..data.points import LabelledPoints
from ..errors import FileFormatError, ValidationError
from .bhm_csv import _time_to_scan
from .kitti import _npz_array, _numeric, _open_npz

__all__ = ["load_carla", "load_carla_params", "load_carla_points"]

logger = logging.getLogger(__name__)

_PARAM_KEYS = ("qhinge_mean", "qgamma_mean_forward", "qw_mean", "qw_var")
_WHAT_PARAMS = "a CARLA kernel parameter file (keys " + ", ".join(_PARAM_KEYS) + ")"
_WHAT_POINTS = "a CARLA test-set file (keys X_test, Y_test)"


def _params_from(z: np.lib.npyio.NpzFile, path: Path) -> KernelParams:
    arr = {k: _numeric(_npz_array(z, k, path, what=_WHAT_PARAMS), k, path) for k in _PARAM_KEYS}
    hinges = arr["qhinge_mean"]
    if hinges.ndim != 2 or hinges.shape[1] != 2:
        raise FileFormatError(f"{path}: key 'qhinge_mean' must have shape (M, 2), got "
                              f"{hinges.shape}")
    m = hinges.shape[0]
    if m == 0:
        raise FileFormatError(f"{path}: key 'qhinge_mean' holds no kernels (shape "
                              f"{hinges.shape}); expected {_WHAT_PARAMS} with at least one")
    for k in _PARAM_KEYS[1:]:
        if arr[k].size != m or (arr[k].ndim == 2 and 1 not in arr[k].shape) or arr[k].ndim > 2:
            raise FileFormatError(f"{path}: key {k!r} must hold {m} values ((1, {m}), ({m}, 1) "
                                  f"or ({m},)) to match 'qhinge_mean', got shape {arr[k].shape}")
    extra = {}
    if "t_transfer_idxs" in z.files:
        t = _numeric(_npz_array(z, "t_transfer_idxs", path, what=_WHAT_PARAMS),
                     "t_transfer_idxs", path).reshape(-1)
        if t.shape != (m,):
            raise FileFormatError(f"{path}: key 't_transfer_idxs' must have shape ({m},), got "
                                  f"{t.shape}")
        extra["time"] = t
    try:
        km = KernelParams(hinges, arr["qgamma_mean_forward"].reshape(-1),
                          arr["qw_mean"].reshape(-1), arr["qw_var"].reshape(-1), 0.0, 0.0,
                          extra=extra)
    except ValidationError as exc:
        raise FileFormatError(f"{path}: invalid kernel parameters: {exc}") from None
    logger.info("%s: %d kernels", path, len(km))
    return km


def _points_from(z: np.lib.npyio.NpzFile, path: Path, split: str) -> LabelledPoints:
    xk, yk = f"X_{split}", f"Y_{split}"
    what = f"a CARLA data file (keys {xk}, {yk})"
    X = _numeric(_npz_array(z, xk, path, what=what), xk, path)
    y = _numeric(_npz_array(z, yk, path, what=what), yk, path).reshape(-1)
    if X.ndim != 2 or X.shape[1] != 3:
        raise FileFormatError(f"{path}: key {xk!r} must have shape (n, 3) = columns t, x, y, "
                              f"got {X.shape}")
    if y.shape != (X.shape[0],):
        raise FileFormatError(f"{path}: key {yk!r} must have shape ({X.shape[0]},) to match "
                              f"{xk!r}, got {y.shape}")
    if not np.isfinite(X).all():
        i = int(np.argwhere(~np.isfinite(X))[0, 0])
        raise FileFormatError(f"{path}: key {xk!r} is not finite at row {i}: {X[i].tolist()}")
    if X.shape[0] == 0:
        raise FileFormatError(f"{path}: key {xk!r} holds no points (shape {X.shape}); expected "
                              f"{what} with at least one point")
    big = np.abs(X[:, 0]) >= 2.0**62
    if big.any():
        i = int(np.argmax(big))
        raise FileFormatError(f"{path}: key {xk!r} has time t = {float(X[i, 0])!r} at row {i}, "
                              "out of range (allowed: |t| < 2**62, a scan index or seconds)")
    bad = (y != 0) & (y != 1)
    if bad.any():
        i = int(np.argmax(bad))
        raise FileFormatError(f"{path}: key {yk!r} has label {float(y[i])} at row {i}; labels must be "
                              "0 (free) or 1 (occupied)")
    pts = LabelledPoints(X[:, 1:3], y.astype(np.int8), _time_to_scan(X[:, 0]),
                         np.arange(X.shape[0], dtype=np.int64))
    logger.info("%s: %d %s points (%d occupied)", path, len(pts), split, pts.n_occupied)
    return pts


def load_carla_params(path: str | Path) -> KernelParams:
    """Read a CARLA kernel parameter file as :class:`~potmap.data.kernels.KernelParams`.

    The model that predicts with them is ``potmap.models.KernelMap.from_params(params)``.

    Parameters
    ----------
    path : str or Path
        An npz with keys ``qhinge_mean``, ``qgamma_mean_forward``, ``qw_mean``, ``qw_var`` and
        optionally ``t_transfer_idxs``.

    Returns
    -------
    KernelParams
        Bias 0, the model's default cutoff; ``extra["time"]`` = ``t_transfer_idxs`` when the file has it.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "params.npz"
    >>> np.savez(p, qhinge_mean=np.zeros((2, 2)), qgamma_mean_forward=np.ones((1, 2)),
    ...          qw_mean=np.ones((2, 1)), qw_var=np.ones((2, 1)))
    >>> load_carla_params(p).n_kernels
    2
    """
    path = Path(path)
    with _open_npz(path, what=_WHAT_PARAMS) as z:
        return _params_from(z, path)


def load_carla_points(path: str | Path, *, split: str = "test") -> LabelledPoints:
    """Read the ``X_<split>``, ``Y_<split>`` points of a CARLA data file.

    Parameters
    ----------
    path : str or Path
        An npz with ``X_test (n, 3)`` (columns ``t, x, y``) and ``Y_test (n,)``.
    split : {"test", "train"}, default "test"
        Which pair of keys to read. (In the published files the train keys are ``None``
        placeholders, which raise :class:`~potmap.errors.FileFormatError`.)

    Returns
    -------
    LabelledPoints
        ``scan`` = ``int(t)``, ``beam`` = row index.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "test.npz"
    >>> np.savez(p, X_test=np.array([[0, 1.0, 2.0], [1, 3.0, 4.0]]), Y_test=np.array([1.0, 0.0]))
    >>> load_carla_points(p).y.tolist()
    [1, 0]
    """
    if split not in ("test", "train"):
        raise ValidationError(f"split must be 'test' or 'train', got {split!r}")
    path = Path(path)
    with _open_npz(path, what=_WHAT_POINTS) as z:
        return _points_from(z, path, split)


def load_carla(path: str | Path, *, kind: str | None = None) -> KernelParams | LabelledPoints:
    """Read a CARLA RSS 2020 file, telling parameter files and test sets apart by their keys.

    Parameters
    ----------
    path : str or Path
        The npz file.
    kind : {"params", "test"}, optional
        Force the kind; by default ``qhinge_mean`` means a parameter file and ``X_test`` a test
        set.

    Returns
    -------
    KernelParams or LabelledPoints

    Raises
    ------
    FileFormatError
        For a file that is neither kind, or is missing keys, or has a bad shape.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "test.npz"
    >>> np.savez(p, X_test=np.array([[0, 1.0, 2.0]]), Y_test=np.array([1.0]))
    >>> type(load_carla(p)).__name__
    'LabelledPoints'
    """
    if kind not in (None, "params", "test"):
        raise ValidationError(f"kind must be None, 'params' or 'test', got {kind!r}")
    path = Path(path)
    with _open_npz(path, what=f"{_WHAT_PARAMS} or {_WHAT_POINTS}") as z:
        if kind is None:
            has_params, has_test = "qhinge_mean" in z.files, "X_test" in z.files
            if has_params and has_test:
                raise FileFormatError(f"{path}: has both kernel parameters and a test set; pass "
                                      "kind='params' or kind='test'")
            if not (has_params or has_test):
                raise FileFormatError(
                    f"{path}: neither a CARLA kernel parameter file (no 'qhinge_mean' key) nor a "
                    f"test set (no 'X_test' key); keys present: {sorted(z.files)}")
            kind = "params" if has_params else "test"
        if kind == "params":
            return _params_from(z, path)
        return _points_from(z, path, "test")
