"""Evaluation: metrics and held-out protocols applied to models."""

from .metrics import Metrics, balanced_subsample, compute_metrics, roc_auc
from .runner import evaluate, evaluate_transfer
from .transfer import TRANSFER_MODELS

__all__ = ["Metrics", "balanced_subsample", "compute_metrics", "roc_auc", "evaluate",
           "evaluate_transfer", "TRANSFER_MODELS"]
