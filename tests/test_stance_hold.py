"""The stance hold (model/stance_hold.py): hips and legs follow the model slowly, nothing else changes."""
import numpy as np

import pytest

from bodyformer.model.stance_hold import FOLLOW, KEEP, StanceHold, hold_stance, stance_dims


def test_stance_dims_are_the_hips_and_leg_blocks():
    bone_of = [None, "Hips", "Spine", "LeftUpperLeg", "LeftLowerLeg", "Head", "RightFoot"]
    dims = stance_dims(bone_of, predicted_joints=[1, 2, 3, 4, 5, 6], root_dim=3)
    # blocks 0 (Hips), 2, 3 (left leg) and 5 (right foot); block k starts at 3 + 6k
    want = [d for k in (0, 2, 3, 5) for d in range(3 + 6 * k, 9 + 6 * k)]
    assert dims.tolist() == want


def test_the_sans_io_hold_equals_the_whole_sequence_function_and_calms_only_its_dims():
    rng = np.random.default_rng(3)
    poses = rng.normal(size=(400, 27)).astype(np.float32)
    dims = np.arange(3, 9)
    held = hold_stance(poses, dims, keep=1.0)
    hold = StanceHold(dims, keep=1.0)
    pushed = np.stack([hold.push(p) for p in poses])
    np.testing.assert_array_equal(pushed, held)
    others = np.setdiff1d(np.arange(27), dims)
    np.testing.assert_array_equal(held[:, others], poses[:, others])
    np.testing.assert_array_equal(held[0], poses[0])
    # white noise of std 1 through the moving average keeps about sqrt(f / (2 - f)) of its spread
    spread = held[100:, dims].std()
    assert spread < 2 * np.sqrt(FOLLOW / (2 - FOLLOW)) and spread > 0.02


def test_the_stance_sent_lies_keep_of_the_way_from_the_mean_to_the_models():
    """In the normalised space the training mean is 0: KEEP scales the moving average of the stance
    dims (the first frame too) and nothing else; 0 is the mean stance on every frame."""
    rng = np.random.default_rng(5)
    poses = (2.0 + rng.normal(size=(200, 27))).astype(np.float32)     # a stance far from the mean
    dims = np.arange(9, 21)
    others = np.setdiff1d(np.arange(27), dims)
    whole = hold_stance(poses, dims, keep=1.0)
    assert 0.0 < KEEP < 1.0
    for keep in (0.0, KEEP, 1.0):
        held = hold_stance(poses, dims, keep=keep)
        np.testing.assert_allclose(held[:, dims], keep * whole[:, dims], rtol=1e-6)
        np.testing.assert_array_equal(held[:, others], poses[:, others])
    assert np.abs(hold_stance(poses, dims)[:, dims]).mean() < 0.6 * np.abs(whole[:, dims]).mean()
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError):
            StanceHold(dims, keep=bad)


def test_the_frame_pipeline_holds_the_stance_of_the_generated_poses(tiny_checkpoint):
    """With the speed limit out of the way, FramePipeline's poses are the generator's poses with
    hold_stance applied to the checkpoint skeleton's hips and legs, and the same elsewhere."""
    from bodyformer.model.checkpoint import load_checkpoint
    from bodyformer.model.pipeline import FramePipeline, checkpoint_stance_dims

    ckpt = load_checkpoint(tiny_checkpoint)
    dims = checkpoint_stance_dims(ckpt)
    assert len(dims) > 0
    rng = np.random.default_rng(0)
    audio = (0.1 * rng.normal(size=16000 * 3)).astype(np.float32)
    runs = {}
    for hold in (False, True):
        pipe = FramePipeline(ckpt, 1, seed=0, use_words=False, hold_stance=hold)
        pipe.limiter.max_step = 1e9
        frames = pipe.push_audio(audio) + pipe.finish()
        runs[hold] = np.stack([(f.pose - pipe.pose_mean) / pipe.pose_std for f in frames])
    np.testing.assert_allclose(runs[True], hold_stance(runs[False], dims), atol=5e-4)  # float32 round trip
    assert np.abs(np.diff(runs[True][:, dims], axis=0)).mean() < np.abs(np.diff(runs[False][:, dims], axis=0)).mean()
