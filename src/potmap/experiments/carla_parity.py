"""``carla-parity``: the authors' CARLA parameter files scored on their test sets.

Town 1 parameters on the Town 1 test set and the transported Town 1 -> Town 2 parameters on the
Town 2 test set, with potmap's predictive (:class:`potmap.models.KernelMap`, truncated sparse
features) and with a direct dense computation of the authors' rule
``p = sigmoid(mu / sqrt(1 + pi sigma^2 / 8))``, ``mu = sum phi w``, ``sigma^2 = sum phi^2 v``
(no truncation, no bias). The two must agree.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..evaluation.metrics import compute_metrics
from ..io.carla import load_carla_params, load_carla_points
from ..models.kernel_map import KernelMap
from ..models.predictive import probit_probability
from .common import ExperimentResult, shared_data_dir, write_outputs

PAIRS = [
    ("town1 -> town1", "carla2d_full_auto.npz", "carla2dtown1fullauto_test2k.npz"),
    ("town1 -> town2 (POT)", "carla2dtown1town2_full_auto_SPARSE3a.npz",
     "carla2dtown2fullauto_test2k.npz"),
]


def direct_probability(km, X: np.ndarray, chunk: int = 256) -> np.ndarray:
    """The authors' predictive with dense, untruncated features (chunked over points)."""
    mu = np.empty(X.shape[0])
    var = np.empty(X.shape[0])
    for s in range(0, X.shape[0], chunk):
        d2 = ((X[s:s + chunk, None, :] - km.hinges[None]) ** 2).sum(-1)
        phi = np.exp(-km.gammas[None] * d2)
        mu[s:s + chunk] = phi @ km.weight_mean
        var[s:s + chunk] = (phi * phi) @ km.weight_var
    return probit_probability(mu, var)


def run(out: Path, *, tiny: bool = False, data_dir: Path | None = None, **_) -> ExperimentResult:
    t0 = time.perf_counter()
    root = (data_dir or shared_data_dir()) / "carla-pot-rss2020"
    rows, skipped = [], []
    for label, params, test in PAIRS:
        pp, tp = root / params, root / test
        if not (pp.exists() and tp.exists()):
            skipped.append(f"{label}: {pp.name} or {tp.name} not found in {root}")
            continue
        km = KernelMap.from_params(load_carla_params(pp))
        pts = load_carla_points(tp)
        X, y = pts.X, pts.y
        if tiny:
            X, y = X[::10], y[::10]  # both classes (the files list hits first)
        p_potmap = km.predict_proba(X)[:, 1]
        p_direct = direct_probability(km, X)
        mp, md = compute_metrics(y, p_potmap), compute_metrics(y, p_direct)
        rows.append({"pair": label, "n_kernels": len(km), "n_test": int(y.size),
                     "acc": mp.acc, "auc": mp.auc, "nll": mp.nll,
                     "acc_balanced": mp.acc_balanced, "nll_balanced": mp.nll_balanced,
                     "n_test_occupied": mp.n_occupied, "n_test_free": mp.n_free,
                     "acc_direct": md.acc, "auc_direct": md.auc, "nll_direct": md.nll,
                     "max_abs_dp": float(np.abs(p_potmap - p_direct).max())})
    cols = [("pair", "parameters -> test set"), ("n_kernels", "kernels"), ("n_test", "test points"),
            ("acc", "ACC"), ("auc", "AUC"), ("nll", "NLL"), ("auc_direct", "AUC (direct)"),
            ("nll_direct", "NLL (direct)"), ("max_abs_dp", "max |p - p_direct|")]
    notes = ("potmap truncates each kernel at 3.5 lengthscales (phi < 2.2e-3); the direct "
             "computation uses every kernel. The authors' files carry no bias weight.")
    return write_outputs(out, "carla-parity", "CARLA parity: the authors' parameter files",
                         rows, cols, notes=notes,
                         command="potmap experiment carla-parity --out results/",
                         skipped=skipped, seconds=time.perf_counter() - t0)
