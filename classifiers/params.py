"""The classifiers' hyper-parameters, without torch or scikit-learn.

The ``classify`` stage checks them when a project loads (:meth:`ClassifyConfig.validate`), so
this module must stay light: ``bkind status`` and ``bkind check`` load projects too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Conv1DParams:
    """Hyper-parameters of the 1D-conv classifier (defaults: the CalMS21 baseline).

    Attributes
    ----------
    window
        Frames on each side of the classified frame.
    stride
        Step between the frames of a window.
    channels
        Output channels of the convolution blocks (one block per entry).
    kernel_size
        Temporal kernel size of every convolution.
    dropout
        Dropout probability after every block.
    epochs, batch_size, lr
        Adam training schedule.
    multilabel
        Independent sigmoid per behaviour instead of one softmax.
    class_weight
        ``"balanced"``: the cross-entropy weighs each behaviour by ``n / (C * n_c)`` of its
        train frames (multi-label: positives by ``negatives / positives``); ``"none"``: the
        CalMS21 baseline's unweighted loss.
    """

    window: int = 100
    stride: int = 2
    channels: tuple[int, ...] = (128, 64, 32)
    kernel_size: int = 5
    dropout: float = 0.5
    epochs: int = 15
    batch_size: int = 128
    lr: float = 1e-3
    multilabel: bool = False
    class_weight: str = "none"

    def __post_init__(self) -> None:
        if self.class_weight not in ("balanced", "none"):
            raise ValueError(f"class_weight must be balanced or none, got {self.class_weight!r}")
        if self.window < 0 or self.stride < 1:
            raise ValueError(
                f"window must be >= 0 and stride >= 1 (got {self.window}, {self.stride})"
            )
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"channels must be a non-empty list of positive ints: {self.channels}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd and positive, got {self.kernel_size}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("epochs, batch_size and lr must be positive")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.n_steps >> len(self.channels) < 1:
            raise ValueError(
                f"a window of {self.n_steps} steps is too short for {len(self.channels)} "
                "max-pool halvings; widen the window or use fewer blocks"
            )

    @property
    def offsets(self) -> np.ndarray:
        """Frame offsets of one window, symmetric around 0."""
        half = self.window // self.stride
        return self.stride * np.arange(-half, half + 1, dtype=np.int64)

    @property
    def n_steps(self) -> int:
        """Time steps per window."""
        return 2 * (self.window // self.stride) + 1

    def steps_per_epoch(self, n_frames: int) -> int:
        """Optimiser steps in one pass over ``n_frames`` train frames.

        One step per batch of ``batch_size`` frames; a last batch of a single frame is
        skipped, since BatchNorm cannot train on one sample.
        """
        full, rest = divmod(n_frames, self.batch_size)
        return full + (rest >= 2)


@dataclass(frozen=True)
class GBMParams:
    """Hyper-parameters of the gradient-boosted classifier.

    Attributes
    ----------
    windows
        Half-widths (frames) of the windows whose mean, std and change describe a frame.
    max_iter, learning_rate, max_leaf_nodes, l2_regularization
        Boosting schedule and tree size (scikit-learn's names).
    class_weight
        ``"balanced"``: each behaviour's frames weigh ``n / (C * n_c)``; ``"none"``: 1.
    train_stride
        Train on every ``train_stride``-th labelled frame (neighbouring frames are nearly
        copies of each other; a stride of 2 halves the cost and loses little).
    """

    windows: tuple[int, ...] = (8, 32)
    max_iter: int = 100
    learning_rate: float = 0.1
    max_leaf_nodes: int = 15
    l2_regularization: float = 1.0
    class_weight: str = "balanced"
    train_stride: int = 2

    def __post_init__(self) -> None:
        if not self.windows or min(self.windows) < 1:
            raise ValueError(f"windows must be positive half-widths, got {list(self.windows)}")
        if self.max_iter < 1 or self.max_leaf_nodes < 2 or self.train_stride < 1:
            raise ValueError("max_iter, train_stride must be >= 1 and max_leaf_nodes >= 2")
        if not 0 < self.learning_rate <= 1 or self.l2_regularization < 0:
            raise ValueError("learning_rate must be in (0, 1] and l2_regularization >= 0")
        if self.class_weight not in ("balanced", "none"):
            raise ValueError(f"class_weight must be balanced or none, got {self.class_weight!r}")

    @property
    def margin(self) -> int:
        """Frames each side that one frame's windowed features read."""
        return max(self.windows)
