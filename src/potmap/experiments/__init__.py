"""The paper's experiments, re-run honestly: ``potmap experiment NAME``.

Each experiment writes a markdown table, figures and JSON into an output folder, with the
command that regenerates it. ``tiny=True`` runs a small configuration (used by the tests).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ValidationError
from .common import ExperimentResult, torch_threads

__all__ = ["EXPERIMENTS", "run_experiment", "ExperimentResult"]


def _registry() -> dict:
    from . import carla_parity, instantaneous, per_time_unit, transfer_exps

    return {"carla-parity": carla_parity.run, "intra-inter": transfer_exps.run_intra_inter,
            "real-transfer": transfer_exps.run_real_transfer,
            "instantaneous": instantaneous.run, "per-time-unit": per_time_unit.run}


EXPERIMENTS = ("carla-parity", "intra-inter", "real-transfer", "instantaneous", "per-time-unit")


def run_experiment(name: str, out: str | Path = "results", *, tiny: bool = False,
                   **kwargs) -> ExperimentResult:
    """Run experiment ``name`` and write its outputs into ``out``.

    Experiments run with one torch intra-op thread (restored afterwards): the transport's
    small batched solves are faster on one thread, timings are steadier on a shared machine, and a
    batched ``torch.linalg.solve`` inside torch's own parallel region (the Sinkhorn-Newton
    polish) was seen to spin forever in MKL's nested thread team on 2 oversubscribed cores.
    """
    reg = _registry()
    if name not in reg:
        raise ValidationError(f"experiment must be one of {tuple(reg)}, got {name!r}")
    with torch_threads(1):
        return reg[name](Path(out), tiny=tiny, **kwargs)
