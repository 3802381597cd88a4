"""Voice activity and NS/SS/LS modes with t' (model/speech/modes.py), Decision 6."""

import shutil
import subprocess

import numpy as np
import pytest

from bodyformer.model.speech.audio import load_audio_16k
from bodyformer.model.speech.mel import log_mel
from bodyformer.model.speech.modes import (LS, NS, SS, TPRIME_CAP, ModeTracker, StreamingVad, causal_modes,
                                           offline_modes, voice_activity)
from bodyformer.model.speech.transcripts import Word


def _vad(pattern: str) -> np.ndarray:
    return np.array([c == "1" for c in pattern])


def test_hangover_keeps_six_silent_frames_as_speech():
    modes, tp = causal_modes(_vad("00" + "111" + "0" * 8 + "1"))
    assert modes.tolist() == [NS, NS] + [SS] * 3 + [SS] * 6 + [NS, NS] + [SS]
    assert tp.tolist() == [0, 1] + list(range(9)) + [0, 1] + [0]


def test_speech_resuming_within_hangover_continues_the_segment():
    modes, tp = causal_modes(_vad("1" + "0" * 6 + "1" + "0"))
    assert modes.tolist() == [SS] * 9
    assert tp.tolist() == list(range(9))


def test_ss_switches_to_ls_after_40_frames_and_tprime_restarts():
    modes, tp = causal_modes(_vad("0" + "1" * 45))
    assert modes.tolist() == [NS] + [SS] * 40 + [LS] * 5
    assert tp.tolist() == [0] + list(range(40)) + list(range(5))


def test_hangover_counts_towards_segment_length():
    # 35 voiced + 6 hangover frames = 41 frames of speech: the 41st is LS
    modes, _ = causal_modes(_vad("1" * 35 + "0" * 8))
    assert modes.tolist() == [SS] * 40 + [LS] + [NS] * 2


def test_pause_up_to_one_second_keeps_the_turn_long():
    # 45 voiced frames (LS from the 41st), 6 hangover frames, 20 NS frames (1 s): the turn goes on
    modes, tp = causal_modes(_vad("1" * 45 + "0" * 26 + "111"))
    assert modes.tolist() == [SS] * 40 + [LS] * 11 + [NS] * 20 + [LS] * 3
    assert tp[-3:].tolist() == [0, 1, 2]


def test_pause_over_one_second_starts_a_new_short_turn():
    modes, _ = causal_modes(_vad("1" * 45 + "0" * 27 + "111"))
    assert modes.tolist() == [SS] * 40 + [LS] * 11 + [NS] * 21 + [SS] * 3


def test_tprime_cap():
    modes, tp = causal_modes(_vad("0" * 250))
    assert np.all(modes == NS)
    assert tp[200] == TPRIME_CAP and tp[-1] == TPRIME_CAP and tp[199] == 199


def test_tracker_matches_batch_on_random_activity():
    rng = np.random.default_rng(3)
    vad = rng.random(3000) < 0.3
    vad[1000:1200] = True
    modes, tp = causal_modes(vad)
    tracker = ModeTracker()
    got = [tracker.push(bool(v)) for v in vad]
    assert [m for m, _ in got] == modes.tolist() and [t for _, t in got] == tp.tolist()
    assert set(modes.tolist()) == {NS, SS, LS}


def test_mode_is_causal():
    rng = np.random.default_rng(4)
    vad = rng.random(500) < 0.5
    m1, t1 = causal_modes(vad)
    vad2 = vad.copy()
    vad2[300:] = ~vad2[300:]
    m2, t2 = causal_modes(vad2)
    assert np.array_equal(m1[:300], m2[:300]) and np.array_equal(t1[:300], t2[:300])


def test_vad_on_synthetic_levels_and_streaming_equality():
    rng = np.random.default_rng(5)
    quiet = rng.standard_normal(16000) * 10 ** (-65 / 20)
    loud = rng.standard_normal(16000) * 10 ** (-20 / 20)
    x = np.concatenate([quiet, loud, quiet])
    vad = voice_activity(x)
    assert not vad[:20].any() and vad[21:40].all() and not vad[41:].any()
    frames = log_mel(x)
    streaming = StreamingVad()
    assert [streaming.push(f) for f in frames] == vad.tolist()
    assert np.array_equal(voice_activity(frames), vad)


def test_vad_noise_floor_adapts_to_steady_noise():
    noise = np.random.default_rng(6).standard_normal(16000 * 5) * 10 ** (-35 / 20)
    vad = voice_activity(noise)
    assert not vad[60:].any()  # a steady fan is not speech once the floor has risen (within 3 s)


@pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng is not installed")
def test_vad_and_modes_on_real_speech(tmp_path):
    wav = tmp_path / "s.wav"
    subprocess.run(["espeak-ng", "-w", str(wav), "Deep learning is an algorithm inspired by how the "
                    "human brain works. And as a result, it has no limits."], check=True)
    speech = load_audio_16k(wav)
    noise = np.random.default_rng(7).standard_normal(32000) * 10 ** (-60 / 20)
    x = np.concatenate([noise, speech + np.resize(noise, speech.size), noise])
    vad = voice_activity(x)
    n_speech = -(-speech.size // 800)
    assert not vad[:40].any() and not vad[40 + n_speech + 1:].any()
    assert vad[40:40 + n_speech].mean() > 0.6
    modes, tp = causal_modes(vad)
    assert modes[39] == NS and modes[40] == SS and modes[80] == LS
    assert (modes[40:40 + n_speech] != NS).mean() > 0.9


def _words(spec):
    return [Word(text, s, e) for text, s, e in spec]


def test_offline_modes_paper_rule():
    words = _words([
        ("hello", 0.5, 0.9), ("there.", 0.9, 1.3),  # sentence of 0.8 s -> SS, ends at a full stop
        ("so", 1.3, 1.6), ("this", 1.7, 2.5), ("is", 2.5, 3.0), ("long", 3.1, 3.6),  # 2.3 s -> LS
        ("ok", 5.0, 5.4),  # after a 1.4 s gap -> SS
    ])
    modes, tp = offline_modes(words, 120)
    assert modes[:10].tolist() == [NS] * 10
    assert modes[10:26].tolist() == [SS] * 16
    assert modes[26:72].tolist() == [LS] * 46
    assert modes[72:100].tolist() == [NS] * 28
    assert modes[100:108].tolist() == [SS] * 8 and modes[108:].tolist() == [NS] * 12
    assert tp[10] == 0 and tp[25] == 15 and tp[26] == 0 and tp[71] == 45 and tp[72] == 0


def test_offline_modes_gap_and_restart_between_sentences():
    words = _words([("a", 0.0, 0.5), ("b.", 0.5, 1.0), ("c", 1.0, 1.5)])
    modes, tp = offline_modes(words, 40)
    assert modes[:30].tolist() == [SS] * 30
    assert tp[19] == 19 and tp[20] == 0  # a new sentence restarts t' even with the same label
    modes, _ = offline_modes(_words([("a", 0.0, 1.0), ("b", 1.2, 3.0)]), 70)
    assert modes[0] == LS  # gap 0.2 s < 0.3 s: one sentence of 3 s
    modes, _ = offline_modes(_words([("a", 0.0, 1.0), ("b", 1.3, 3.0)]), 70)
    assert modes[0] == SS and modes[20:26].tolist() == [NS] * 6 and modes[26] == SS
