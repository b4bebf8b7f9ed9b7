"""Class balance: weights that let a rare behaviour count as much as a common one."""

from __future__ import annotations

import numpy as np


def class_weights(y: np.ndarray, n_classes: int) -> np.ndarray:
    """Per-class weights ``n / (C_seen * n_c)`` of the labelled frames ``y`` (0 for unseen)."""
    counts = np.bincount(y, minlength=n_classes).astype(np.float64)
    seen = counts > 0
    w = np.zeros(n_classes)
    w[seen] = len(y) / (seen.sum() * counts[seen])
    return w
