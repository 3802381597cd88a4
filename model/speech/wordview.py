"""The live view of words: what the encoder sees of the words at each frame (DESIGN Decision 7).

Pure functions shared by training (``prepare`` / ``train``) and the live word track.

Timing (in frames of 1/20 s; times may be fractional):

- With lookahead L, frame t is fed to the encoder when audio through frame t+L has arrived, i.e. at
  time ``t + L + 1``. What is fed is never recomputed.
- Word i spans frames ``[first_i, stop_i)`` (``words.word_frame_span``) and is recognised at
  ``arrival_i`` (ASR lag included; in training ``arrival = end_s * 20 + delay * 20``). Arrivals
  are made non-decreasing (an ASR emits words in order), so the words recognised at any moment
  are a prefix of the transcript.
- At feed time ``T = t + L + 1`` the recognised words are those with ``arrival <= T``. Frame t gets:

  1. the feature of the last recognised word whose span contains t, if any;
  2. else, if t is at or after the end of the last recognised word (or no word is recognised yet)
     and voice activity says speech at t: the predicted next words after that word's history
     (n-gram top-1 chained, up to ``MAX_PREDICTED`` = 3), each ``PREDICTED_WORD_FRAMES`` = 6 frames
     (300 ms), starting at the last recognised word's end (frame 0 when nothing is recognised yet,
     using the predictions after the empty history);
  3. else zero.

The predictions come from ``word_track_predictor()``, in training and live alike: the n-gram with the
gesture lexicon's words (model/corpus/lexicon.json) left out of what it may guess. A recognised
word may name a gesture; a guess must not: the n-gram's lexicon guesses ("that", "first", "way",
"there") were right about the coming words' class 14 % of the time on the test split, and each made
the avatar point or raise its hands at a word nobody said (docs/RESULTS.md, "Guesses that gestured").

``live_word_view`` computes this for a whole clip; ``LiveWordView`` is the same rule as a sans-I/O
object that the realtime word track drives frame by frame; they agree exactly.
"""

from __future__ import annotations

import bisect
from typing import Sequence

import numpy as np

from bodyformer.model.speech.audio import FPS

PREDICTED_WORD_FRAMES = 6  # 300 ms per predicted word
KEEP_WORDS = 256           # LiveWordView forgets words older than this many arrivals once they are over
MAX_PREDICTED = 3


def word_track_predictor():
    """The next-word predictor of the word track: never guesses a gesture-lexicon word."""
    from bodyformer.model.corpus.lexicon import load_lexicon
    from bodyformer.model.speech.nextword import NextWordPredictor

    return NextWordPredictor(never_guess=load_lexicon().word_class)


# Recognition delay (word end -> word available), seconds, drawn uniformly: the central 90 % (p5-p95)
# of pocketsphinx's measured emission lag on the corpus's Piper test speech (docs/RESULTS.md, "ASR on
# natural speech"). Change it only here; the prepared cache and the checkpoint depend on it.
RECOGNITION_DELAY_RANGE_S = (0.45, 1.05)


def recognition_delays(rng: np.random.Generator, n: int, lo_s: float | None = None,
                       hi_s: float | None = None) -> np.ndarray:
    """(n,) recognition delays in seconds, uniform in [lo_s, hi_s] (default RECOGNITION_DELAY_RANGE_S)."""
    lo = RECOGNITION_DELAY_RANGE_S[0] if lo_s is None else lo_s
    hi = RECOGNITION_DELAY_RANGE_S[1] if hi_s is None else hi_s
    return rng.uniform(lo, hi, int(n))


def arrival_frames(end_s: Sequence[float], delays_s: Sequence[float]) -> np.ndarray:
    """Arrival times in (fractional) frames: (word end + recognition delay) * 20."""
    return (np.asarray(end_s, np.float64) + np.asarray(delays_s, np.float64)) * FPS


def _as_predicted(pred, dim):
    pred = np.zeros((0, dim), np.float32) if pred is None else np.asarray(pred, np.float32)
    return pred.reshape(-1, dim)[:MAX_PREDICTED]


def _predicted_feature(pred: np.ndarray, anchor: int, t: int):
    if t < anchor:
        return None
    slot = (t - anchor) // PREDICTED_WORD_FRAMES
    return pred[slot] if slot < pred.shape[0] else None


def live_word_view(first_frames, stop_frames, arrivals, features, predicted, predicted_empty,
                   vad, lookahead: int) -> np.ndarray:
    """(F, D) float32 word features as the encoder sees them live (see module docstring).

    first_frames, stop_frames: (N,) int, word i spans [first_i, stop_i).
    arrivals: (N,) float, frames at which word i is recognised.
    features: (N, D) the words' features. predicted: (N, k<=3, D), the predicted next words' features
    after words[:i+1]; predicted_empty: (k<=3, D), after the empty history. vad: (F,) bool.
    """
    vad = np.asarray(vad, dtype=bool).reshape(-1)
    features = np.asarray(features, np.float32)
    n_words = len(first_frames)
    dim = features.shape[1] if features.ndim == 2 and features.shape[0] else np.asarray(predicted_empty).shape[-1]
    first = np.asarray(first_frames, np.int64).reshape(-1)
    stop = np.asarray(stop_frames, np.int64).reshape(-1)
    arrive = np.maximum.accumulate(np.asarray(arrivals, np.float64).reshape(-1)) if n_words else np.zeros(0)
    empty = _as_predicted(predicted_empty, dim)
    out = np.zeros((vad.size, dim), np.float32)
    for t in range(vad.size):
        n = int(np.searchsorted(arrive, t + lookahead + 1, side="right"))  # recognised: arrival <= T
        if n:
            spanning = np.nonzero((first[:n] <= t) & (t < stop[:n]))[0]
            if spanning.size:
                out[t] = features[spanning[-1]]
                continue
        if not vad[t]:
            continue
        if n:
            vec = _predicted_feature(_as_predicted(predicted[n - 1], dim), int(stop[n - 1]), t)
        else:
            vec = _predicted_feature(empty, 0, t)
        if vec is not None:
            out[t] = vec
    return out


def word_spans(words, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """(first, stop) frame arrays of transcript Words, by ``words.word_frame_span``."""
    from bodyformer.model.speech.words import word_frame_span

    spans = [word_frame_span(w.start_s, w.end_s, n_frames) for w in words]
    first = np.array([a for a, _ in spans], np.int64)
    stop = np.array([b for _, b in spans], np.int64)
    return first, stop


def transcript_word_view(words, features, predicted, predicted_empty, vad, lookahead: int,
                         delays_s) -> np.ndarray:
    """The training view of a transcript: each word visible from its end + its recognition delay."""
    first, stop = word_spans(words, len(vad))
    arrivals = arrival_frames([w.end_s for w in words], delays_s)
    return live_word_view(first, stop, arrivals, features, predicted, predicted_empty, vad, lookahead)


class LiveWordView:
    """The live word view, frame by frame, for the realtime word track (sans-I/O).

    ``add_word`` as each recognised word arrives (in transcript order), then ``feature(t, vad_t)``
    once per frame t = 0, 1, 2, ... at the moment frame t is fed to the encoder. Words pushed with an
    arrival later than the frame's feed time ``t + lookahead + 1`` are held back until it, so a
    caller replaying a transcript may push words early; a live caller passes the current time.
    """

    def __init__(self, dim: int, lookahead: int, predicted_empty=None):
        self.dim = int(dim)
        self.lookahead = int(lookahead)
        self._empty = _as_predicted(predicted_empty, self.dim)
        self._first: list[int] = []
        self._stop: list[int] = []
        self._max_stop: list[int] = []  # max of _stop[0..j]
        self._arrive: list[float] = []
        self._features: list[np.ndarray] = []
        self._predicted: list[np.ndarray] = []
        self._next_frame = 0

    def add_word(self, first_frame: int, stop_frame: int, arrival_frame: float, feature, predicted=None) -> None:
        """A recognised word spanning [first_frame, stop_frame), available from arrival_frame."""
        arrival = float(arrival_frame)
        if self._arrive:
            arrival = max(arrival, self._arrive[-1])
        self._first.append(int(first_frame))
        self._stop.append(int(stop_frame))
        self._max_stop.append(max(int(stop_frame), self._max_stop[-1] if self._max_stop else 0))
        self._arrive.append(arrival)
        self._features.append(np.asarray(feature, np.float32).reshape(self.dim))
        self._predicted.append(_as_predicted(predicted, self.dim))

    def _forget_before(self, limit: int, t: int) -> int:
        """Drop the oldest words (at most ``limit``, never the last arrived one) that end by frame t:
        frames are fed in order, so they can never be shown again, and a live run may last hours.
        Their stops stay in the later ``_max_stop`` values, which remain valid upper bounds."""
        k = 0
        while k < limit and self._stop[k] <= t:
            k += 1
        for lst in (self._first, self._stop, self._max_stop, self._arrive, self._features, self._predicted):
            del lst[:k]
        return k

    def set_predicted_empty(self, predicted_empty) -> None:
        """The predictions after the empty history, when they become known after the start."""
        self._empty = _as_predicted(predicted_empty, self.dim)

    @property
    def next_frame(self) -> int:
        return self._next_frame

    def feature(self, t: int, voiced: bool) -> np.ndarray:
        """(D,) feature of frame t, which is being fed now (at time t + lookahead + 1)."""
        if t != self._next_frame:
            raise ValueError(f"frames must be fed in order: expected {self._next_frame}, got {t}")
        self._next_frame += 1
        n = bisect.bisect_right(self._arrive, t + self.lookahead + 1)
        if n > 2 * KEEP_WORDS:
            n -= self._forget_before(n - KEEP_WORDS, t)
        for j in range(n - 1, -1, -1):
            if self._max_stop[j] <= t:
                break  # no word up to j reaches frame t
            if self._first[j] <= t < self._stop[j]:
                return self._features[j].copy()
        zero = np.zeros(self.dim, np.float32)
        if not voiced:
            return zero
        if n:
            vec = _predicted_feature(self._predicted[n - 1], self._stop[n - 1], t)
        else:
            vec = _predicted_feature(self._empty, 0, t)
        return zero if vec is None else vec.copy()


def predicted_word_features(words: Sequence[str], predictor, embedder, pca) -> tuple[np.ndarray, np.ndarray]:
    """Features of the predicted next words after each history words[:i+1], and after nothing.

    Returns (predicted (N, 3, 32), predicted_empty (3, 32)). Each predicted word is embedded, like a
    real word, in the past context of the history followed by the predictions before it.
    """
    from bodyformer.model.speech.transcripts import normalise_word

    norm = [normalise_word(w) for w in words]
    window = embedder.context_words + 1
    contexts = []
    for i in range(-1, len(norm)):
        history = norm[max(0, i + 1 - window):i + 1]
        preds = predictor.predict_sequence(norm[:i + 1], MAX_PREDICTED)
        contexts.extend(embedder.contexts(history + preds)[-MAX_PREDICTED:])
    vectors = pca.transform(embedder.embed_contexts(contexts)).reshape(len(norm) + 1, MAX_PREDICTED, -1)
    return vectors[1:], vectors[0]
