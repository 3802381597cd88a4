"""Stance hold: the hips' rotation and the legs follow the model only slowly.

In the corpus the lower body holds one stance per clip (model/corpus/compose.py, layer 1): the hips'
rotation and every leg joint are constant within a clip. The speech-only decoder predicts every
frame afresh (ModelConfig.feed_previous_pose = False), so what it gives for those joints wobbles from
frame to frame: on the test split the bundled model's feet moved at 0.04-0.06 m/s where the ground
truth's are still, and the hips' rotation, counter-rotated by the legs, swayed the whole upper body
(docs/RESULTS.md, "Where the motion is off"). The hold keeps the stance the model chooses and drops
the wobble; the arms, spine and head are untouched.

The corpus draws each clip's stance independently of its speech, so the speech cannot tell the model
which stance the clip's ground truth holds: its deviation from the training mean stance is a guess
that only costs. The hold keeps KEEP of it (0 would stand every clip and seed alike at the mean,
1 keeps the model's whole guess); docs/RESULTS.md, "The stance toward the mean", measures the range.

Conventions
  - Poses are vectors in the model's normalised space, D = root_dim + 6 J: the root translation,
    then one 6D block per predicted joint (as in model/pose_limit.py).
  - The held blocks are those of the joints whose humanoid bone is in STANCE_BONES (the decoder's
    bone map, model/motion/humanoid.py), so any skeleton with a humanoid mapping works.
  - Each held block is an exponential moving average with weight FOLLOW per 50 ms frame (a time
    constant of 1 / FOLLOW = 50 frames, 2.5 s), starting from the first frame's value, and is sent
    scaled by KEEP: in the normalised space the training mean stance is 0, so the stance sent lies
    KEEP of the way from the mean to the model's. It adds no delay to the other joints and never
    looks ahead.
"""
from __future__ import annotations

import numpy as np

STANCE_BONES = frozenset({"Hips", "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToes",
                          "RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToes"})
FOLLOW = 0.02
KEEP = 0.5


def stance_dims(bone_of_joint: list, predicted_joints: list[int], root_dim: int = 3,
                block: int = 6) -> np.ndarray:
    """Indices of the pose-vector values that belong to stance joints."""
    dims = []
    for k, j in enumerate(predicted_joints):
        if bone_of_joint[j] in STANCE_BONES:
            start = root_dim + block * k
            dims.extend(range(start, start + block))
    return np.asarray(dims, np.int64)


def hold_stance(poses: np.ndarray, dims: np.ndarray, follow: float = FOLLOW, keep: float = KEEP) -> np.ndarray:
    """(T, D) poses with the `dims` values replaced by KEEP x their causal moving average (StanceHold
    over the whole sequence: one rule, one place)."""
    hold = StanceHold(dims, follow, keep)
    return np.stack([hold.push(p) for p in np.asarray(poses, np.float32)]) if len(poses) else \
        np.zeros((0,) + np.shape(poses)[1:], np.float32)


class StanceHold:
    """Sans-I/O: push the model's pose for each frame in order, get the pose with its stance held
    (the same numbers as `hold_stance` over the whole sequence)."""

    def __init__(self, dims: np.ndarray, follow: float = FOLLOW, keep: float = KEEP):
        if not 0.0 < follow <= 1.0:
            raise ValueError("follow must be in (0, 1]")
        if not 0.0 <= keep <= 1.0:
            raise ValueError("keep must be in [0, 1]")
        self.dims = np.asarray(dims, np.int64)
        self.follow = np.float32(follow)
        self.keep = np.float32(keep)
        self.held: np.ndarray | None = None          # the moving average, before KEEP

    def push(self, pose: np.ndarray) -> np.ndarray:
        out = np.array(pose, np.float32, copy=True).reshape(-1)
        if self.held is None:
            self.held = out[self.dims].copy()
        else:
            self.held = self.held + self.follow * (out[self.dims] - self.held)
        out[self.dims] = self.keep * self.held
        return out
