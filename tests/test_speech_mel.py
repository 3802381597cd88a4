"""Causal log-mel (model/speech/mel.py), Decision 5."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bodyformer.model.speech.mel import (N_FFT, N_MELS, StreamingMel, hz_to_mel, log_mel, mel_filterbank,
                                         mel_to_hz)


def _stream(x, sizes):
    mel = StreamingMel()
    outs, i, k = [], 0, 0
    while i < x.size:
        n = sizes[k % len(sizes)]
        outs.append(mel.push(x[i:i + n]))
        i += n
        k += 1
    outs.append(mel.flush())
    return np.concatenate(outs)


@pytest.mark.parametrize("n_samples,frames", [(0, 0), (1, 1), (799, 1), (800, 1), (801, 2), (16000, 20)])
def test_frame_count_is_ceil(n_samples, frames):
    out = log_mel(np.full(n_samples, 0.1))
    assert out.shape == (frames, N_MELS) and out.dtype == np.float32


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 9000), sizes=st.lists(st.integers(1, 5000), min_size=1, max_size=8),
       seed=st.integers(0, 2 ** 16))
def test_streaming_equals_offline(n, sizes, seed):
    x = np.random.default_rng(seed).standard_normal(n) * 0.1
    np.testing.assert_allclose(_stream(x, sizes), log_mel(x), atol=1e-5, rtol=0)


def test_streaming_size_one_and_one_huge_chunk():
    x = np.random.default_rng(0).standard_normal(4321) * 0.3
    np.testing.assert_allclose(_stream(x, [1]), log_mel(x), atol=1e-5, rtol=0)
    np.testing.assert_allclose(_stream(x, [10 ** 6]), log_mel(x), atol=1e-5, rtol=0)


def test_frames_are_emitted_as_soon_as_complete():
    mel = StreamingMel()
    assert mel.push(np.ones(799)).shape == (0, N_MELS)
    assert mel.push(np.ones(1)).shape == (1, N_MELS)
    assert mel.push(np.ones(1600)).shape == (2, N_MELS)
    assert mel.flush().shape == (0, N_MELS)


def test_causal_window_ends_at_frame_end():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(8000) * 0.1
    y = x.copy()
    y[4000:] = rng.standard_normal(4000)  # change the future from sample 4000 (frame 5) on
    a, b = log_mel(x), log_mel(y)
    np.testing.assert_array_equal(a[:5], b[:5])
    assert np.abs(a[5] - b[5]).max() > 0.1
    # frame 3 ends at sample 3200 and reaches back 1024 samples, to 2176 (Hann weight 0 there, so the
    # first sample it hears is 2177): a loud click at 2175 leaves it alone, one at 2177 does not
    before, inside = x.copy(), x.copy()
    before[2175] = inside[2177] = 1e4
    np.testing.assert_array_equal(log_mel(before)[3:], a[3:])
    assert np.abs(log_mel(before)[2] - a[2]).max() > 0.1
    assert np.abs(log_mel(inside)[3] - a[3]).max() > 1e-3


def test_silence_floor_and_tone_band():
    assert np.all(log_mel(np.zeros(1600)) == np.float32(np.log(1e-10)))
    t = np.arange(16000) / 16000
    out = log_mel(np.sin(2 * np.pi * 1000 * t))
    centres = mel_to_hz(np.linspace(0, hz_to_mel(8000), N_MELS + 2))[1:-1]
    assert np.argmax(out[10]) == np.argmin(np.abs(centres - 1000))


def test_filterbank_shape_and_coverage():
    fb = mel_filterbank()
    assert fb.shape == (N_MELS, N_FFT // 2 + 1)
    assert fb.max() <= 1.0 and np.all(fb.sum(axis=1) > 0)  # no empty band
    np.testing.assert_allclose(mel_to_hz(hz_to_mel([0.0, 700.0, 8000.0])), [0, 700, 8000])
