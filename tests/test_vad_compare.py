"""The voice-activity choice against word-level labels: espeak-ng speech with pauses, clean and in noise."""
from __future__ import annotations

import numpy as np
import pytest

from bodyformer.model.speech import vad_compare as V

from engines import espeak_missing


@pytest.fixture(scope="module")
def clip():
    """About 20 s: sentences from two voices with short and long pauses, and their word times."""
    if espeak_missing():
        pytest.skip(espeak_missing())
    from bodyformer.model.corpus.tts import SpeechRequest, speak_clip
    from bodyformer.model.speech.transcripts import Word

    texts = ["Hello everyone, thank you for coming today.", "Look over there.",
             "We built this small robot during the long winter and it can wave at people.",
             "Yes.", "Please sit down and make yourselves comfortable while we get ready."]
    utts = speak_clip([SpeechRequest(t, "en-us+m3" if i % 2 else "en+f2", 160, 50, 50) for i, t in enumerate(texts)],
                      seed=2)
    pauses_s = [1.5, 0.2, 3.0, 0.8, 2.5, 2.0]
    pieces, words, t = [np.zeros(int(pauses_s[0] * 16000), np.float32)], [], pauses_s[0]
    for u, pause in zip(utts, pauses_s[1:]):
        words += [Word(w.text, t + w.start_s, t + w.end_s) for w in u.words]
        pieces += [u.audio, np.zeros(int(pause * 16000), np.float32)]
        t += u.duration_s + pause
    return np.concatenate(pieces), words


def _score(vad, words, n):
    s = V.frame_scores(vad, V.truth_speech(words, n))
    return s["mode_correct"] / s["frames"], s["speech_correct"] / s["frames"]


def test_the_chosen_vad_agrees_with_the_labels_on_a_clean_clip(clip):
    from bodyformer.model.speech.mel import log_mel
    from bodyformer.model.speech.modes import voice_activity

    audio, words = clip
    mel = log_mel(audio)
    mode_acc, speech_acc = _score(voice_activity(mel), words, len(mel))
    assert mode_acc >= 0.90 and speech_acc >= 0.90, (mode_acc, speech_acc)


def test_the_chosen_vad_holds_up_in_fan_noise_where_the_energy_rule_does_not(clip):
    from bodyformer.model.speech.mel import log_mel

    audio, words = clip
    noisy = V.condition_audio(audio, "pink10", seed=1, babble_sources=[])
    mel = log_mel(noisy)
    now, _ = _score(V.subband_vad(mel), words, len(mel))
    before, _ = _score(V.energy_vad(mel), words, len(mel))
    assert now >= 0.80 and now > before + 0.1, (now, before)


@pytest.mark.skipif(not V.webrtc_available(), reason="webrtcvad-wheels is not installed")
def test_webrtc_detector_frames_line_up_with_model_frames(clip):
    audio, words = clip
    vad = V.webrtc_vad(audio, 3)
    assert vad.shape == (-(-audio.size // 800),)
    mode_acc, _ = _score(vad, words, vad.size)
    assert mode_acc >= 0.85


def _one_clip_corpus(folder, clip, manifest_clip: str) -> None:
    from bodyformer.model.speech.audio import write_wav
    from bodyformer.model.speech.transcripts import write_tsv

    audio, words = clip
    for sub in ("wav", "tsv"):
        (folder / sub).mkdir()
    write_wav(folder / "wav" / "test_0000.wav", audio)
    write_tsv(folder / "tsv" / "test_0000.tsv", words)
    (folder / "manifest.json").write_text('{"clips": [' + manifest_clip + ']}')


def test_comparison_table_on_a_tiny_corpus(tmp_path, clip):
    _one_clip_corpus(tmp_path, clip, '{"name": "test_0000", "split": "test"}')
    result = V.compare(tmp_path, "test", conditions=("clean", "reverb"))
    row = result["detectors"]["subband (now)"]
    assert set(row) == {"clean", "reverb"} and row["clean"]["mode_acc"] >= 0.9
    assert "| subband (now) |" in V.format_table(result)


def test_mode_rule_sweep_scores_each_rule_per_engine(tmp_path, clip):
    """--mode-rules: the heard and the true speech of each clip through other hangover / turn-gap
    rules, one accuracy per condition and speech engine; the chosen rule agrees on a clean clip."""
    _one_clip_corpus(tmp_path, clip, '{"name": "test_0000", "split": "test", "tts": "espeak"}')
    result = V.mode_rule_sweep(tmp_path, [(6, 0), (6, 20)], conditions=("clean", "pink10"))
    assert set(result["rules"]) == {"6:0", "6:20"}
    for row in result["rules"].values():
        assert set(row) == {"clean/espeak", "pink10/espeak"}
        assert all(0.0 <= v <= 1.0 for v in row.values())
    assert result["rules"]["6:20"]["clean/espeak"] >= 0.9
    assert "| 6:20 |" in V.format_rule_table(result)
    assert V.main(["--data", str(tmp_path), "--mode-rules", "6"]) == 2     # a bad rule: one line, exit 2
