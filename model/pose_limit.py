"""A speed limit on generated motion: no pops when the speaking mode changes.

A causal model cannot anticipate speech; the training motion starts gestures up to a quarter
second before the voice. Right after a speech onset (and at other speaking-mode changes) the model
therefore jumps, in one 50 ms frame, to where the ground truth already is: a hand 20-30 cm in
one frame. The limiter spreads such a jump over the next few frames and leaves ordinary motion
untouched; it adds no latency.

Conventions
  - Poses are vectors in the model's normalised space (each dimension divided by its training
    standard deviation), D = root_dim + 6 J: the root translation and one 6D block per joint.
  - The size of a step from pose a to pose b is the sum over blocks of ||b_j - a_j|| (the root
    translation is one block), the same per-block change norms as the magnitude loss
    (losses.change_norms), summed over the pose.
  - MAX_STEP: the largest allowed step per frame. The ground truth of corpus/bandai-voices's training
    split has steps of median 1.4, 99th percentile 11.4, 99.9th 19.1, largest 33.0 in these units;
    the bundled model's pops at speech onsets are 20-25. 11.4 lets 99 % of real frames through.
  - A step above MAX_STEP is scaled down to MAX_STEP (direction kept); the output then trails the
    model until it catches up. The limiter follows its own output, so a pop becomes a fast move.
"""
from __future__ import annotations

import numpy as np

MAX_STEP = 11.4


def step_size(a: np.ndarray, b: np.ndarray, root_dim: int = 3, block: int = 6) -> float:
    """Sum over blocks of the change norm from pose a to pose b (both (D,))."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    size = float(np.linalg.norm(d[:root_dim])) if root_dim else 0.0
    joints = d[root_dim:].reshape(-1, block)
    return size + float(np.linalg.norm(joints, axis=1).sum())


def limit_step(prev: np.ndarray, new: np.ndarray, max_step: float = MAX_STEP,
               root_dim: int = 3, block: int = 6) -> np.ndarray:
    """new, or the point on the way from prev to new whose step is max_step."""
    return _limited(prev, new, max_step, root_dim, block)[0]


def _limited(prev, new, max_step, root_dim, block) -> tuple[np.ndarray, bool]:
    new = np.asarray(new, np.float32)
    size = step_size(prev, new, root_dim, block)
    if size <= max_step:
        return new, False
    prev = np.asarray(prev, np.float32)
    return prev + (new - prev) * np.float32(max_step / size), True


class PoseLimiter:
    """Sans-I/O: push the model's pose for each frame in order, get the pose to show."""

    def __init__(self, max_step: float = MAX_STEP, root_dim: int = 3, block: int = 6):
        if max_step <= 0:
            raise ValueError("max_step must be positive")
        self.max_step, self.root_dim, self.block = float(max_step), int(root_dim), int(block)
        self.last: np.ndarray | None = None
        self.limited_frames = 0

    def push(self, pose: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, np.float32).reshape(-1)
        out = pose
        if self.last is not None:
            out, limited = _limited(self.last, pose, self.max_step, self.root_dim, self.block)
            self.limited_frames += int(limited)
        self.last = out
        return out
