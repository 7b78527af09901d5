"""Evaluation: metrics and held-out protocols applied to models, and the model registry."""

from . import builtin_models  # noqa: F401  (registers potmap's own models first)
from .metrics import Metrics, balanced_subsample, compute_metrics, roc_auc
from .registry import model_names, register_model, unregister_model
from .runner import evaluate, evaluate_transfer
from .transport_runs import TRANSFER_MODELS

__all__ = ["Metrics", "balanced_subsample", "compute_metrics", "roc_auc", "evaluate",
           "evaluate_transfer", "TRANSFER_MODELS", "register_model", "unregister_model",
           "model_names"]
