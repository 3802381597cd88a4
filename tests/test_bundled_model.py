"""The bundled checkpoint on the bundled demo clip (issue 4: "synth with the default checkpoint gives
lively motion while speech is present and calm motion in silence"): real model, real speech.
Numbers measured on it go in docs/RESULTS.md; this only checks the direction, with a margin."""
from pathlib import Path

import numpy as np

from bodyformer.model.synth import load_model, read_audio, speed_ratio, synth_streaming

DEMO_WAV = Path(__file__).resolve().parents[1] / "model" / "assets" / "demo.wav"


def test_the_bundled_model_moves_more_while_speaking_than_in_the_pauses():
    ckpt = load_model()                                   # the default: model/assets/bodyformer-live.pt
    assert not ckpt.config.feed_previous_pose             # the speech-only decoder the card describes
    audio = read_audio(DEMO_WAV)
    poses, modes, _ = synth_streaming(ckpt, audio, [], seed=0, lookahead_frames=1, use_words=False)
    assert len(poses) == len(modes) and (modes == 0).sum() > 40 and (modes > 0).sum() > 100
    r = speed_ratio(ckpt, poses, modes)
    # measured 1.96 (seed 0) on this clip, whose pauses are only 1-1.5 s; the checkpoint bundled before: 0.84
    assert r["ratio"] > 1.6, r
    assert np.isfinite(poses).all()
