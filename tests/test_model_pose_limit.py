"""The speed limit on generated motion (model/pose_limit.py): pops become fast moves, ordinary
motion passes untouched, and the live pipeline applies it."""
import numpy as np
import pytest
import torch

from bodyformer.model import losses
from bodyformer.model.pose_limit import MAX_STEP, PoseLimiter, limit_step, step_size

D = 3 + 6 * 4


def test_step_size_is_the_summed_block_change_norm_of_the_losses():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, D)).astype(np.float32)
    pair = torch.tensor(np.stack([a, b]))[None]
    assert step_size(a, b) == pytest.approx(float(losses.change_norms(pair).sum()), rel=1e-5)


def test_small_steps_pass_and_a_pop_is_cut_to_the_limit_along_its_direction():
    rng = np.random.default_rng(1)
    a = rng.normal(size=D).astype(np.float32)
    near = a + 0.01 * rng.normal(size=D).astype(np.float32)
    assert np.array_equal(limit_step(a, near, max_step=1.0), near)
    far = a + 5.0 * rng.normal(size=D).astype(np.float32)
    cut = limit_step(a, far, max_step=1.0)
    assert step_size(a, cut) == pytest.approx(1.0, rel=1e-4)
    direction = (far - a) / np.linalg.norm(far - a)
    assert np.allclose((cut - a) / np.linalg.norm(cut - a), direction, atol=1e-5)


def test_the_limiter_spreads_a_jump_over_frames_then_follows_exactly():
    still = np.zeros(D, np.float32)
    jumped = np.zeros(D, np.float32)
    jumped[3:] = 1.0                                   # every joint block moves by sqrt(6)
    size = step_size(still, jumped)
    lim = PoseLimiter(max_step=size / 3.5)
    outs = [lim.push(p) for p in [still] + [jumped] * 6]
    steps = [step_size(a, b) for a, b in zip(outs, outs[1:])]
    assert steps[:3] == pytest.approx([size / 3.5] * 3, rel=1e-4)    # three full-speed frames
    assert np.allclose(outs[4], jumped) and np.allclose(outs[-1], jumped)
    assert lim.limited_frames == 3                     # the fourth step is short enough
    with pytest.raises(ValueError):
        PoseLimiter(max_step=0)


def test_the_default_limit_passes_ordinary_corpus_like_motion():
    """Smooth motion of a size the ground truth has at its 99th percentile is not touched."""
    t = np.arange(200)[:, None]
    poses = (np.sin(0.3 * t + np.arange(D)[None]) * 2.0).astype(np.float32)
    assert max(step_size(a, b) for a, b in zip(poses, poses[1:])) < MAX_STEP
    lim = PoseLimiter()
    assert np.array_equal(np.stack([lim.push(p) for p in poses]), poses)
    assert lim.limited_frames == 0


def test_the_frame_pipeline_limits_every_pose_it_gives(tiny_checkpoint):
    """The live path (FramePipeline, which synth and live share) applies the limiter: with a
    tight limit no shown pose steps further than it, and the model's pose differs where cut."""
    from bodyformer.model.checkpoint import load_checkpoint
    from bodyformer.model.pipeline import FramePipeline
    ckpt = load_checkpoint(tiny_checkpoint)
    rng = np.random.default_rng(0)
    audio = (0.1 * rng.normal(size=16000 * 3) * (np.arange(48000) % 16000 < 8000)).astype(np.float32)
    pipe = FramePipeline(ckpt, 1, seed=0, use_words=False)
    pipe.limiter.max_step = 0.05
    frames = pipe.push_audio(audio) + pipe.finish()
    norm = np.stack([(f.pose - pipe.pose_mean) / pipe.pose_std for f in frames])
    steps = [step_size(a, b) for a, b in zip(norm, norm[1:])]
    assert len(frames) == 60 and max(steps) <= 0.05 * 1.02   # float32 round trip
    assert pipe.limiter.limited_frames > 0
