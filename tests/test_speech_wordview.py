"""The live word view (model/speech/wordview.py), Decision 7."""

import numpy as np
import pytest

from bodyformer.model.speech.transcripts import Word
from bodyformer.model.speech.words import word_features
from bodyformer.model.speech.wordview import (PREDICTED_WORD_FRAMES, RECOGNITION_DELAY_RANGE_S, LiveWordView,
                                              arrival_frames, live_word_view, recognition_delays,
                                              transcript_word_view)

D = 4


def _feat(v):
    return np.full(D, float(v), np.float32)


def _case():
    # word 0 spans frames [2, 6) and arrives at 10; word 1 spans [8, 12) and arrives at 20
    first, stop, arrive = [2, 8], [6, 12], [10.0, 20.0]
    feats = np.stack([_feat(1), _feat(2)])
    predicted = np.stack([np.stack([_feat(11), _feat(12), _feat(13)]), np.stack([_feat(21), _feat(22), _feat(23)])])
    empty = np.stack([_feat(-1), _feat(-2), _feat(-3)])
    return first, stop, arrive, feats, predicted, empty


def _ids(view):
    return view[:, 0].astype(int).tolist()


def test_hand_made_case_lookahead_zero():
    first, stop, arrive, feats, predicted, empty = _case()
    vad = np.ones(40, bool)
    view = live_word_view(first, stop, arrive, feats, predicted, empty, vad, lookahead=0)
    # frame t is fed at t+1: word 0 visible from t=9, word 1 from t=19
    expected = ([-1] * 6 + [-2] * 3            # t=0..8: nothing recognised, predictions after nothing
                + [11] * 3                      # t=9..11: after word 0 (ends at 6): slot (t-6)//6 = 0
                + [12] * 6 + [13] * 1           # t=12..17 slot 1, t=18 slot 2
                # t=19..: word 1 visible; its predictions are timed from its end (12), so the first
                # one's slot (t=12..17) has passed already
                + [22] * 5 + [23] * 6
                + [0] * 10)                     # t=30..39: three predictions used up
    # frames 2..5 were fed before word 0 arrived, and 8..11 before word 1: never recomputed
    assert _ids(view) == expected


def test_hand_made_case_lookahead_and_vad():
    first, stop, arrive, feats, predicted, empty = _case()
    vad = np.ones(30, bool)
    vad[13:15] = False
    view = live_word_view(first, stop, arrive, feats, predicted, empty, vad, lookahead=5)
    # with L=5 frame t is fed at t+6: word 0 visible from t=4, word 1 from t=14
    assert _ids(view)[:4] == [-1, -1, -1, -1]
    assert _ids(view)[4:6] == [1, 1]  # late part of word 0 still reaches the encoder
    assert _ids(view)[6:8] == [11, 11]
    assert _ids(view)[8:13] == [11, 11, 11, 11, 12]  # word 1 not visible yet: predictions continue
    assert _ids(view)[13:15] == [0, 0]  # silence: no predictions
    assert _ids(view)[15:19] == [21, 21, 21, 22]  # word 1 visible at t=14 but [8,12) were already fed


def test_large_lookahead_gives_the_full_transcript_view():
    first, stop, arrive, feats, predicted, empty = _case()
    vad = np.zeros(14, bool)
    view = live_word_view(first, stop, arrive, feats, predicted, empty, vad, lookahead=100)
    assert _ids(view) == [0, 0, 1, 1, 1, 1, 0, 0, 2, 2, 2, 2, 0, 0]


def test_no_words_and_empty_predictions():
    vad = np.ones(10, bool)
    view = live_word_view([], [], [], np.zeros((0, D)), np.zeros((0, 3, D)), np.zeros((0, D)), vad, 1)
    assert view.shape == (10, D) and not view.any()


def _random_case(rng, n_words=30, n_frames=300):
    gaps = rng.integers(0, 8, n_words)
    lens = rng.integers(1, 12, n_words)
    first = np.cumsum(gaps + np.r_[0, lens[:-1]])
    stop = first + lens
    arrive = stop + rng.uniform(0, 25, n_words)  # not monotonic: the view makes it so
    feats = rng.standard_normal((n_words, D)).astype(np.float32)
    predicted = rng.standard_normal((n_words, 3, D)).astype(np.float32)
    empty = rng.standard_normal((3, D)).astype(np.float32)
    vad = rng.random(n_frames) < 0.7
    return first, stop, arrive, feats, predicted, empty, vad


@pytest.mark.parametrize("lookahead", [0, 1, 7, 20])
def test_live_object_equals_batch_function(lookahead):
    rng = np.random.default_rng(lookahead)
    first, stop, arrive, feats, predicted, empty, vad = _random_case(rng)
    batch = live_word_view(first, stop, arrive, feats, predicted, empty, vad, lookahead)
    live = LiveWordView(D, lookahead, empty)
    pending = list(range(len(first)))
    got = []
    for t in range(vad.size):
        now = t + lookahead + 1
        # push words as a live ASR would: each once its arrival time has come
        while pending and np.maximum.accumulate(arrive)[pending[0]] <= now:
            i = pending.pop(0)
            live.add_word(first[i], stop[i], arrive[i], feats[i], predicted[i])
        got.append(live.feature(t, bool(vad[t])))
    np.testing.assert_array_equal(np.stack(got), batch)
    assert (batch != 0).any(axis=1).mean() > 0.3


def test_live_object_forgets_old_words_without_changing_the_view():
    """A run of hours must not keep every word: past KEEP_WORDS arrivals the oldest finished words go,
    and the view stays equal to the batch function's over all of them."""
    from bodyformer.model.speech import wordview

    rng = np.random.default_rng(5)
    n_words = 3 * wordview.KEEP_WORDS
    first, stop, arrive, feats, predicted, empty, vad = _random_case(rng, n_words=n_words, n_frames=n_words * 14)
    batch = live_word_view(first, stop, arrive, feats, predicted, empty, vad, 1)
    live = LiveWordView(D, 1, empty)
    got, i, held = [], 0, 0
    for t in range(vad.size):
        while i < n_words and np.maximum.accumulate(arrive)[i] <= t + 2:
            live.add_word(first[i], stop[i], arrive[i], feats[i], predicted[i])
            i += 1
        got.append(live.feature(t, bool(vad[t])))
        held = max(held, len(live._features))
    np.testing.assert_array_equal(np.stack(got), batch)
    assert i == n_words and held <= 2 * wordview.KEEP_WORDS + 1 < n_words


def test_live_object_holds_back_words_pushed_early():
    rng = np.random.default_rng(9)
    first, stop, arrive, feats, predicted, empty, vad = _random_case(rng)
    batch = live_word_view(first, stop, arrive, feats, predicted, empty, vad, 2)
    live = LiveWordView(D, 2, empty)
    for i in range(len(first)):  # a transcript replay pushes everything up front
        live.add_word(first[i], stop[i], arrive[i], feats[i], predicted[i])
    got = np.stack([live.feature(t, bool(vad[t])) for t in range(vad.size)])
    np.testing.assert_array_equal(got, batch)
    with pytest.raises(ValueError):
        live.feature(0, True)


def test_recognition_delays_and_arrivals():
    rng = np.random.default_rng(0)
    d = recognition_delays(rng, 1000)
    lo, hi = RECOGNITION_DELAY_RANGE_S
    assert d.shape == (1000,) and d.min() >= lo and d.max() <= hi and d.std() > 0.1
    np.testing.assert_allclose(arrival_frames([1.0, 2.0], [0.5, 0.25]), [30.0, 45.0])
    assert PREDICTED_WORD_FRAMES == 6


def test_transcript_view_delays_words_and_converges_to_full_view():
    words = [Word("okay", 0.0, 0.3), Word("so", 0.3, 0.6), Word("timing", 1.1, 1.5)]
    feats = np.stack([_feat(1), _feat(2), _feat(3)])
    predicted = np.zeros((3, 3, D), np.float32)
    vad = np.ones(40, bool)
    full = word_features(words, feats, 40)
    # no delay and a lookahead longer than any word: the whole-transcript view
    np.testing.assert_array_equal(transcript_word_view(words, feats, predicted, None, vad, 40, [0, 0, 0]), full)
    # a 0.5 s delay with L=1: "okay" (ends at frame 6) arrives at 16; frames fed at t+2 >= 16 are t >= 14
    view = transcript_word_view(words, feats, predicted, None, vad, 1, [0.5, 0.5, 0.5])
    assert not view[:22].any()  # "so" arrives at 22, frames 6..11 long fed; "timing" spans 22..29
    assert _ids(view)[22:30] == [0] * 8  # "timing" arrives at (1.5+0.5)*20 = 40, too late for all its frames
    # a 0.2 s delay with L=6: "timing" arrives at 34 and frames fed at t+7 >= 34 (t >= 27) still get it
    view = transcript_word_view(words, feats, predicted, None, vad, 6, [0.2, 0.2, 0.2])
    assert _ids(view)[20:32] == [0, 0, 0, 0, 0, 0, 0, 3, 3, 3, 0, 0]
