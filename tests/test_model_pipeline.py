"""The frame pipeline (model/pipeline.py) that synth and live share: the stream's length."""
import numpy as np
import pytest


@pytest.mark.parametrize("n_samples, chunk", [(16000 * 2, 320), (16000 * 2 + 123, 1000), (799, 799),
                                              (0, 512)])
def test_frames_at_finish_says_before_the_finish_how_many_poses_the_stream_makes(
        tiny_checkpoint, n_samples, chunk):
    """The engine stops the playout at the stream's last frame before the (slow) finish, so the
    count known then must be the count made: every pose once, frames 0..n-1, none after."""
    from bodyformer.model.checkpoint import load_checkpoint
    from bodyformer.model.pipeline import FramePipeline
    ckpt = load_checkpoint(tiny_checkpoint)
    audio = (0.1 * np.random.default_rng(1).normal(size=n_samples)).astype(np.float32)
    pipe = FramePipeline(ckpt, 2, seed=0, use_words=False)
    frames = []
    for i in range(0, n_samples, chunk):
        frames += pipe.push_audio(audio[i:i + chunk])
    expected = pipe.frames_at_finish()
    frames += pipe.finish()
    assert [f.frame for f in frames] == list(range(expected))
    assert expected == -(-n_samples // 800)
