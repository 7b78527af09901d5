"""ABHM's background and steps against the kNN floor and BHM on the dev logs.

Runs with no arguments on the defaults: the dev logs (freiburg-079, csail, freiburg-campus;
their first ``--max-scans`` = 30 scans: ABHM is slow), protocols beams, blocks, sparse and
forward (``--checkpoints`` = 3 checkpoints of horizon 10, so ABHM is refitted 3 times, not
10), seed 0. Each log and protocol is scored for the kNN floor, BHM (its defaults, sequential)
and ABHM variants, in the same run so that the fit times per scan compare:

    no background (``NO_BACKGROUND``: the defaults of earlier releases) -> BHM background
    (``background="bhm"``, still 500 steps with the early stop)
    -> BHM background, 100, 50 and 20 steps; a coarse background (100 steps)

It prints a table, and with ``--json PATH`` writes every figure (rows resume: a rerun skips the
rows the file holds). ``python benchmarks/report.py`` renders the JSON into
``docs/defaults.md``. Use dev logs only to choose a default (``docs/protocols.md``).

    python benchmarks/abhm_basis.py [--logs csail ...] [--protocols beams ...]
                                    [--variants ...] [--json docs/figures/abhm_basis_dev.json]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

from bhm_basis import ablate, ablation_parser, tiny  # noqa: E402
from potmap.models.abhm import NO_BACKGROUND, flat_params  # noqa: E402

#: ABHM variants (model options, the configs' fields by their flat names, as evaluate records
#: them); the floor and BHM come first in every run
VARIANTS: dict[str, dict] = {
    "abhm, no background": flat_params(NO_BACKGROUND),
    "abhm, bhm background": {**flat_params(NO_BACKGROUND), "background": "bhm"},
    "abhm, bhm background, 100 steps": {"background": "bhm", "n_steps": 100, "tol": None},
    "abhm, coarse background, 100 steps": {"background": "coarse", "n_steps": 100,
                                           "tol": None},
    "abhm, bhm background, 50 steps": {"background": "bhm", "n_steps": 50, "tol": None},
    "abhm, bhm background, 20 steps": {"background": "bhm", "n_steps": 20, "tol": None},
}


def main(argv=None) -> int:
    ap = ablation_parser(__doc__, VARIANTS, 30)
    ap.add_argument("--checkpoints", type=int, default=3, help="forward's checkpoints")
    args = ap.parse_args(argv)
    tiny(args, ["abhm, bhm background, 20 steps"])
    torch.set_num_threads(1)
    variants = {"knn floor": ("knn", {}), "bhm": ("bhm", {}),
                **{v: ("abhm", VARIANTS[v]) for v in args.variants}}
    return ablate(args, variants, "python benchmarks/abhm_basis.py " + " ".join(
        argv if argv is not None else sys.argv[1:]),
        evaluate_kw={"forward": {"checkpoints": args.checkpoints}})


if __name__ == "__main__":
    raise SystemExit(main())
