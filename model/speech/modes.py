"""Voice activity and speaking modes NS / SS / LS with time-in-mode t' (DESIGN Decision 6).

Modes come from audio voice activity, not from ASR words (words arrive too late); the same
functions serve ``prepare`` and the live word track.

**Voice activity** (``voice_activity``, ``StreamingVad``) is causal: frame k's decision uses only
frames <= k. It compares each mel band with that band's noise floor (a sub-band SNR detector with a
minimum-statistics floor; chosen over the full-band energy rule and webrtcvad by measurement on the
corpus, clean, in pink and babble noise at 30/10/5 dB SNR and in a reverberant room:
``model/speech/vad_compare.py``, table in docs/RESULTS.md). Per frame and band, the level in dB is
``10 log10(mel power)``; the band's floor is the minimum of its level over the previous
``FLOOR_WINDOW_FRAMES`` = 40 frames (2 s), and never below ``BAND_FLOOR_MIN_DB`` (the band level of
white noise at ``INITIAL_FLOOR_DB`` = -60 dBFS, so digital silence does not sink it). A frame is voiced
when the mean over bands 2-26 of ``clip(level - floor, 0, 30)`` is at least ``BAND_SNR_DB`` = 4 dB, or
its full-band level is at least ``SPEECH_OVER_FLOOR_DB`` = 10 dB above that level's own 2 s minimum (a
narrow-band sound, e.g. a pure tone, lifts few bands but the whole level), and its full-band level (``frame_level_db``: white noise of RMS X dBFS reads about X) is at least
``MIN_SPEECH_DB`` (so silence with a little hiss is never speech). The floor is updated after the
frame's decision. A steady fan is silence again 2 s after it starts; the price: a sound held
without any dip for more than 2 s (a sung note, a test tone) fades to silence after 2 s, which
speech, with its gaps between syllables and words, does not do (corpus: 99 % of frames right); a pause shorter than 2 s keeps
the floor of the noise before it. The previous full-band rule is kept as ``EnergyVad`` (a level at
least ``SPEECH_OVER_FLOOR_DB`` above a floor that follows the level down at once and rises at most
``FLOOR_RISE_DB_PER_FRAME``) for comparison.

**Causal modes** (``causal_modes``, ``ModeTracker``): speech begins at the first voiced frame and
ends after ``HANGOVER_FRAMES`` = 6 frames (300 ms) of silence; those hangover frames are still speech
(so the label never looks ahead). Everything outside speech is NS. Speech segments whose pause
between them (counted from the end of the hangover) is at most ``TURN_GAP_FRAMES`` = 20 frames (1 s)
belong to one speaking *turn*; a turn is SS for its first ``LONG_AFTER_FRAMES`` = 40 speech frames
(2 s) and LS from then on. The turn rule was chosen by measurement (docs/RESULTS.md, "Speaking
modes"): without it every comma pause of 0.3-0.5 s (Piper's are about 0.35 s) restarted SS, and a
pause just under or just over 300 ms then split the heard and the transcript's labels for 2 s, so
that NS/SS/LS frame accuracy on Piper speech was 83 % clean and 62 % at 10 dB SNR (with it: 98 % /
93 %). t' counts frames since the current label began (0 on the label's first frame), restarts at
every label change (SS->LS included) and stops at ``TPRIME_CAP`` = 200.

**Offline modes** (``offline_modes``, the paper's appendix A): sentences come from the transcript: a
sentence ends at a word ending in ``.``, ``?`` or ``!`` or where the next word starts ``gap_s``
(0.3 s) or more after this one ends. A sentence lasting more than 2 s (last end - first start) is LS,
otherwise SS, on the frames it spans; frames outside every sentence are NS. t' restarts at every
sentence and every label change.
"""

from __future__ import annotations

import numpy as np

NS, SS, LS = 0, 1, 2
MODE_NAMES = ("NS", "SS", "LS")

HANGOVER_FRAMES = 6  # 300 ms at 20 fps
TURN_GAP_FRAMES = 20  # 1 s: a shorter pause does not end the speaking turn (SS/LS counting)
LONG_AFTER_FRAMES = 40  # 2 s
TPRIME_CAP = 200

# Voice activity thresholds (levels in dB, white noise of RMS X dBFS reads X).
LEVEL_OFFSET_DB = 41.4  # 10 log10(mean mel power) of 0 dBFS white noise under mel.py's recipe
SPEECH_OVER_FLOOR_DB = 10.0
MIN_SPEECH_DB = -50.0
INITIAL_FLOOR_DB = -60.0
FLOOR_RISE_DB_PER_FRAME = 0.5   # EnergyVad only
FLOOR_WINDOW_FRAMES = 40        # 2 s of band minima: the noise floor
BAND_SNR_DB = 4.0               # mean sub-band SNR that makes a frame voiced
BAND_SNR_CAP_DB = 30.0
FIRST_SNR_BAND = 2              # bands 0-1 (< 120 Hz) are mostly hum and rumble
_DB_PER_NEPER = 10.0 / np.log(10.0)   # log-mel (natural log of power) -> dB

SENTENCE_GAP_S = 0.3
LONG_SENTENCE_S = 2.0
_SENTENCE_END = (".", "?", "!")


def frame_level_db(log_mel_frames: np.ndarray) -> np.ndarray:
    """(F,) level in dB of each (27,) log-mel frame (white noise of RMS X dBFS reads about X)."""
    m = np.asarray(log_mel_frames, np.float64)
    return 10.0 * np.log10(np.mean(np.exp(m), axis=-1)) - LEVEL_OFFSET_DB


class EnergyVad:
    """The previous causal full-band energy detector (kept for comparison): push one log-mel frame."""

    def __init__(self):
        self.floor_db = INITIAL_FLOOR_DB

    def push_level(self, level_db: float) -> bool:
        voiced = level_db >= self.floor_db + SPEECH_OVER_FLOOR_DB and level_db >= MIN_SPEECH_DB
        self.floor_db = max(INITIAL_FLOOR_DB, min(level_db, self.floor_db + FLOOR_RISE_DB_PER_FRAME))
        return bool(voiced)

    def push(self, log_mel_frame: np.ndarray) -> bool:
        return self.push_level(float(frame_level_db(np.asarray(log_mel_frame)[None, :])[0]))

    def push_frames(self, log_mel_frames: np.ndarray) -> np.ndarray:
        return np.array([self.push_level(float(x)) for x in frame_level_db(log_mel_frames)], dtype=bool)


def _band_floor_min_db() -> np.ndarray:
    """(27,) band levels (dB of mel power) of white noise at INITIAL_FLOOR_DB under mel.py's recipe."""
    from bodyformer.model.speech.mel import WINDOW_SAMPLES, mel_filterbank

    hann = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(WINDOW_SAMPLES) / WINDOW_SAMPLES)
    per_bin = 10.0 ** (INITIAL_FLOOR_DB / 10.0) * float(np.sum(hann ** 2))
    return 10.0 * np.log10(per_bin * mel_filterbank().sum(axis=1))


class StreamingVad:
    """Causal sub-band SNR voice-activity detector: push one log-mel frame, get one bool."""

    def __init__(self):
        self._history = None          # (FLOOR_WINDOW_FRAMES, bands) band levels in dB, a ring
        self._count = 0

    def push(self, log_mel_frame: np.ndarray) -> bool:
        band_db = _DB_PER_NEPER * np.asarray(log_mel_frame, np.float64).reshape(-1)
        if self._history is None:
            self._history = np.empty((FLOOR_WINDOW_FRAMES, band_db.size))
            self._levels = np.empty(FLOOR_WINDOW_FRAMES)
            self._floor_min = _band_floor_min_db()[:band_db.size] if band_db.size == 27 else \
                np.full(band_db.size, -np.inf)
        if self._count:
            floor = np.maximum(self._floor_min, self._history[:min(self._count, FLOOR_WINDOW_FRAMES)].min(axis=0))
        else:
            floor = self._floor_min
        snr = float(np.mean(np.clip(band_db - floor, 0.0, BAND_SNR_CAP_DB)[FIRST_SNR_BAND:]))
        level = 10.0 * np.log10(np.mean(10.0 ** (band_db / 10.0))) - LEVEL_OFFSET_DB
        full_floor = min(self._levels[:min(self._count, FLOOR_WINDOW_FRAMES)].min(), level) \
            if self._count else INITIAL_FLOOR_DB
        loud = level >= max(full_floor, INITIAL_FLOOR_DB) + SPEECH_OVER_FLOOR_DB
        voiced = (snr >= BAND_SNR_DB or loud) and level >= MIN_SPEECH_DB
        self._history[self._count % FLOOR_WINDOW_FRAMES] = band_db
        self._levels[self._count % FLOOR_WINDOW_FRAMES] = level
        self._count += 1
        return bool(voiced)

    def push_frames(self, log_mel_frames: np.ndarray) -> np.ndarray:
        return np.array([self.push(f) for f in np.asarray(log_mel_frames)], dtype=bool)


def voice_activity(audio_or_log_mel: np.ndarray) -> np.ndarray:
    """(F,) bool voice activity from 16 kHz mono audio (1-D) or log-mel frames (F, 27)."""
    x = np.asarray(audio_or_log_mel)
    if x.ndim == 1:
        from bodyformer.model.speech.mel import log_mel

        x = log_mel(x)
    return StreamingVad().push_frames(x)


class ModeTracker:
    """Sans-I/O causal mode rule: push one frame's voice activity, get (mode, t')."""

    def __init__(self, hangover_frames: int = HANGOVER_FRAMES, turn_gap_frames: int = TURN_GAP_FRAMES):
        self.hangover_frames = int(hangover_frames)
        self.turn_gap_frames = int(turn_gap_frames)
        self.new_turn_after = self.hangover_frames + self.turn_gap_frames  # silent frames
        self.in_speech = False
        self.silent_run = self.new_turn_after + 1  # silent frames since the last voiced one (capped)
        self.turn_frames = 0  # speech frames of the current speaking turn so far
        self.mode = None
        self.tprime = 0

    def push(self, voiced: bool) -> tuple[int, int]:
        if voiced:
            if not self.in_speech:
                self.in_speech = True
                if self.silent_run > self.new_turn_after:
                    self.turn_frames = 0          # a new turn
            self.silent_run = 0
        else:
            self.silent_run = min(self.silent_run + 1, self.new_turn_after + 1)
            if self.silent_run > self.hangover_frames:
                self.in_speech = False
        if self.in_speech:
            self.turn_frames += 1
            mode = SS if self.turn_frames <= LONG_AFTER_FRAMES else LS
        else:
            mode = NS
        self.tprime = 0 if mode != self.mode else min(self.tprime + 1, TPRIME_CAP)
        self.mode = mode
        return mode, self.tprime


def causal_modes(vad: np.ndarray, hangover_frames: int = HANGOVER_FRAMES,
                 turn_gap_frames: int = TURN_GAP_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """(modes int8[F] with 0=NS 1=SS 2=LS, t' int64[F]) from per-frame voice activity.
    The two rule constants are parameters only for the measurement that chose them
    (vad_compare ``--mode-rules``); everything else uses the defaults."""
    vad = np.asarray(vad, dtype=bool).reshape(-1)
    tracker = ModeTracker(hangover_frames, turn_gap_frames)
    modes = np.zeros(vad.size, np.int8)
    tprime = np.zeros(vad.size, np.int64)
    for k, v in enumerate(vad):
        modes[k], tprime[k] = tracker.push(bool(v))
    return modes, tprime


def tprime_from_labels(labels: np.ndarray, starts: np.ndarray | None = None) -> np.ndarray:
    """t' for a label sequence: restarts where the label changes (or ``starts`` is True), capped."""
    labels = np.asarray(labels)
    out = np.zeros(labels.size, np.int64)
    for k in range(labels.size):
        restart = k == 0 or labels[k] != labels[k - 1] or (starts is not None and starts[k])
        out[k] = 0 if restart else min(out[k - 1] + 1, TPRIME_CAP)
    return out


def sentences(words, gap_s: float = SENTENCE_GAP_S) -> list[list]:
    """Group words into sentences (see module docstring)."""
    groups: list[list] = []
    for w in words:
        if groups:
            prev = groups[-1][-1]
            if prev.text.rstrip("\"')]").endswith(_SENTENCE_END) or w.start_s - prev.end_s >= gap_s:
                groups.append([w])
                continue
            groups[-1].append(w)
        else:
            groups.append([w])
    return groups


def offline_modes(words, n_frames: int, gap_s: float = SENTENCE_GAP_S) -> tuple[np.ndarray, np.ndarray]:
    """The paper's transcript rule: (modes int8[F], t' int64[F])."""
    from bodyformer.model.speech.words import word_frame_span

    modes = np.zeros(int(n_frames), np.int8)
    starts = np.zeros(int(n_frames), bool)
    for group in sentences(words, gap_s):
        first, stop = word_frame_span(group[0].start_s, group[-1].end_s, n_frames)
        if first >= stop:
            continue
        long_ = group[-1].end_s - group[0].start_s > LONG_SENTENCE_S
        modes[first:stop] = LS if long_ else SS
        starts[first] = True
    return modes, tprime_from_labels(modes, starts)
