"""Evaluation: metrics and held-out protocols applied to models."""

from .metrics import Metrics, balanced_subsample, compute_metrics, roc_auc
from .transfer import TRANSFER_MODELS, evaluate_transfer

__all__ = ["Metrics", "balanced_subsample", "compute_metrics", "roc_auc", "evaluate_transfer",
           "TRANSFER_MODELS"]
