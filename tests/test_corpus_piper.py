"""Piper in the corpus: deterministic for a seed, plausible word times, a tiny corpus with both engines."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from engines import espeak_missing, piper_missing

SHARED = Path(__file__).resolve().parents[2] / "shared"
MOCAP = SHARED / "data" / "bandai-namco"


needs_piper = pytest.mark.skipif(piper_missing() is not None, reason=f"Piper is missing: {piper_missing()}")


@needs_piper
def test_piper_is_deterministic_for_a_seed_and_its_word_times_are_plausible():
    from bodyformer.model.corpus.tts import PIPER_VOICE, SpeechRequest, speak_clip
    from bodyformer.model.speech.recognize import transcribe

    reqs = [SpeechRequest("Hello there, my friend.", PIPER_VOICE, 160, 50, 50),
            SpeechRequest("Please come over here and look at this screen.", PIPER_VOICE, 140, 40, 60)]
    a = speak_clip(reqs, seed=3)
    b = speak_clip(reqs, seed=3)
    c = speak_clip(reqs, seed=4)
    assert all(np.array_equal(x.audio, y.audio) and x.words == y.words for x, y in zip(a, b))
    assert not all(x.audio.size == y.audio.size and np.array_equal(x.audio, y.audio) for x, y in zip(a, c))
    assert [w.text for w in a[1].words] == "Please come over here and look at this screen".split()
    for u in a:
        assert all(0 <= w.start_s < w.end_s <= u.duration_s + 1e-3 for w in u.words)
        assert all(p.end_s <= q.start_s + 1e-3 for p, q in zip(u.words, u.words[1:]))
    # the comma's pause lies between "there" and "my"
    assert a[0].words[2].start_s - a[0].words[1].end_s > 0.1
    # pocketsphinx finds the same words at about the same times (median onset difference < 80 ms)
    audio = np.concatenate([a[1].audio, np.zeros(8000, np.float32)])
    hyp = transcribe(audio)
    ref = {w.text.lower(): w.start_s for w in a[1].words}
    diffs = [abs(h.start_s - ref[h.text.lower()]) for h in hyp if h.text.lower() in ref]
    assert len(diffs) >= 5
    assert float(np.median(diffs)) < 0.08


def test_engine_choice_is_per_clip_and_keeps_the_test_split():
    from bodyformer.model.corpus.build import clip_engine, parse_engines
    from bodyformer.model.errors import UserError

    both = parse_engines("piper,espeak")
    assert both == ["espeak", "piper"]
    with pytest.raises(UserError):
        parse_engines("festival")
    all_splits = {"train", "validation", "test"}
    picks = [clip_engine(1, i, "test", both, 0.3, all_splits) for i in range(200)]
    assert 0.2 < picks.count("piper") / 200 < 0.4
    # Piper only in the test split: the test clips' engines are the same as with Piper everywhere
    assert picks == [clip_engine(1, i, "test", both, 0.3, {"test"}) for i in range(200)]
    assert {clip_engine(1, i, "train", both, 0.3, {"test"}) for i in range(50)} == {"espeak"}
    assert {clip_engine(1, i, "train", ["espeak"], 0.3, all_splits) for i in range(50)} == {"espeak"}


@needs_piper
@pytest.mark.skipif(espeak_missing() is not None, reason=f"espeak-ng is missing: {espeak_missing()}")
@pytest.mark.skipif(not MOCAP.is_dir(), reason="../shared/data/bandai-namco (the mocap) is not beside the checkout")
def test_a_tiny_corpus_builds_with_both_engines(tmp_path):
    from bodyformer.model.corpus.build import clip_engine, clip_splits
    from bodyformer.model.speech.audio import read_wav
    from bodyformer.model.speech.transcripts import read_transcript
    from bodyformer.realtime.cli import main

    all_splits = {"train", "validation", "test"}
    seed = next(s for s in range(1, 200)
                if {clip_engine(s, i, sp, ["espeak", "piper"], 0.5, all_splits)
                    for i, sp in enumerate(clip_splits(2, s))} == {"espeak", "piper"})
    out = tmp_path / "ds"
    rc = main(["corpus", "build", "--mocap", str(MOCAP), "--out", str(out), "--seed", str(seed), "--clips", "2",
               "--max-mocap", "12", "--clip-seconds", "6", "8", "--tts", "espeak,piper", "--piper-fraction", "0.5"])
    assert rc == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["tts"]["engines"] == ["espeak", "piper"]
    assert {c["tts"] for c in manifest["clips"]} == {"espeak", "piper"}
    for c in manifest["clips"]:
        audio, sr = read_wav(out / "wav" / f"{c['name']}.wav")
        words = read_transcript(out / "tsv" / f"{c['name']}.tsv")
        assert sr == 16000 and len(words) >= 2
        assert all(0 <= w.start_s < w.end_s <= len(audio) / sr for w in words)
        if c["tts"] == "piper":
            assert c["voice"].startswith("piper:")
        rms = np.sqrt(np.mean(audio[: len(audio) // 800 * 800].reshape(-1, 800) ** 2, axis=1))
        spoken = np.zeros(len(rms), bool)
        for w in words:
            spoken[int(w.start_s * 20): int(np.ceil(w.end_s * 20))] = True
        assert rms[spoken].mean() > 10 * rms[~spoken].mean()
    assert "Piper" in (out / "README.md").read_text()


def test_words_are_matched_phrase_by_phrase_when_the_phonemizer_joins_words():
    """espeak's phonemizer joins "from the" into one phoneme word; the text's words must still not
    straddle the comma's pause: each phrase's words stay inside that phrase's own span."""
    from bodyformer.model.corpus.tts import match_words

    texts = ["Yes", "the", "view", "from", "the", "hill", "because", "we", "came"]
    ends = [True, False, False, False, False, True, False, False, True]
    # phoneme words (start, end, phrase): "Yes" | "the view fromthe hill" | "because we came"
    spans = [(0, 100, 0), (300, 350, 1), (350, 450, 1), (450, 560, 1), (560, 700, 1),
             (1200, 1300, 2), (1300, 1350, 2), (1350, 1500, 2)]
    got = match_words(texts, spans, ends)
    assert [w[0] for w in got] == texts
    assert got[0][1:] == (0, 100)
    assert all(300 <= a < b <= 700 for _, a, b in got[1:6])          # inside phrase 1, not in the pause
    assert [w[1:] for w in got[6:]] == [(1200, 1300), (1300, 1350), (1350, 1500)]
    starts = [a for _, a, _ in got]
    assert starts == sorted(starts)
    # counts that agree are matched one to one, phrases or not
    assert match_words(["a", "b"], [(0, 5), (7, 9)]) == [("a", 0, 5), ("b", 7, 9)]
