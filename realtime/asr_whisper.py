"""`--asr whisper`: Whisper base, streamed by re-transcribing a growing buffer (whisper_streaming's policy).

Same contract as realtime/asr.py (``feed(audio, capture_ns) -> list[WordEvent]``, ``flush()``,
``reset()``; final words first, each once, in time order, never overlapping; then, when it changed,
the whole unstable tail as ``final=False``), run by the same ``AsrWorker`` thread.

How it streams:

- **Gate.** A causal energy voice-activity detector on the 20 fps log-mel (model.speech.modes
  ``StreamingVad``) opens an utterance at the first voiced frame, keeping ``preroll_s`` before it.
  Outside utterances only the pre-roll is kept and Whisper is never called: silence costs nothing.
- **Buffer.** The utterance's audio grows; every ``update_interval_s`` of new audio the whole buffer
  is transcribed again (encoder context cut to the buffer + 1 s, ``whisper_model.context_frames_for``).
- **Commit** (``TimedAgreement``, LocalAgreement-2 by time): a word becomes final when two
  consecutive hypotheses agree on it (same normalised text, in order) beyond the last committed
  word. Hypothesis words that end before the last committed end, or that repeat its last words, are
  dropped first; that makes the rule independent of where the buffer starts, so trimming the buffer
  needs no bookkeeping (the count-based ``asr.LocalAgreement`` assumes hypotheses that keep their
  first words, which a trimmed buffer does not).
- **Trim.** Past ``trim_after_s`` the buffer is cut at the end of the last committed sentence
  (a word ending in . ? !), else, past ``max_buffer_s``, at the last committed word; the committed
  text cut away is Whisper's prompt (its last 200 characters), so it keeps the context.
- **End.** ``end_silence_s`` of silence ends the utterance: one last transcription, committed whole.
- **Hallucinations.** Segments that Whisper's own guards reject (whisper_model.plausible: repetition
  loops, text over silence) are dropped, and a hypothesis keeps at most ``MAX_WORDS_PER_S`` words per
  second of buffer (a loop that slipped through would otherwise be committed, as both hypotheses agree).

Times: a hypothesis word's times are seconds in the buffer; + the buffer's first stream sample gives
stream samples, mapped to capture time through the chunks fed (``clock.SampleTimeline``).
Text: Whisper's word with its outer punctuation removed ("everyone," -> "everyone").
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from bodyformer.model.speech.audio import SAMPLE_RATE_HZ
from bodyformer.model.speech.transcripts import normalise_word
from bodyformer.model.speech.whisper_model import clean_text
from bodyformer.realtime.asr import Word, WordEvent
from bodyformer.realtime.clock import SampleTimeline
from bodyformer.realtime.clock import MonotonicClock

FRAME_SAMPLES = SAMPLE_RATE_HZ // 20  # the VAD decides per 50 ms frame
PROMPT_CHARS = 200
MAX_WORDS_PER_S = 6.0  # fast speech is about 4 words/s
# Chosen by `bodyformer bench asr` (docs/RESULTS.md "ASR backends"): 0.5 s gives word lag p50 1.0 s
# at 0.30 CPU s/s, 1.0 s gives 1.6 s at 0.15; same WER. Training assumes words 0.3-1 s late.
UPDATE_INTERVAL_S = 0.5
_SENTENCE_END = (".", "?", "!")


# -- the stabiliser (pure) -----------------------------------------------------------------------
class TimedAgreement:
    """LocalAgreement-2 over hypotheses of a buffer that grows and is trimmed; times in any one unit.

    ``update(hyp)`` -> (newly final words, current tail); ``finish(hyp)`` commits the fresh part of
    ``hyp`` (default: the last tail) whole and forgets the tail. Committed words are never taken
    back. ``tolerance`` (same unit as the times): a word whose end is at most this far past the last
    committed end is a re-recognition of committed audio and is dropped; ``max_ngram``: the longest
    run of last committed words that a hypothesis may repeat at its start (dropped too).
    """

    def __init__(self, tolerance: int = 0, max_ngram: int = 5):
        self.tolerance = int(tolerance)
        self.max_ngram = int(max_ngram)
        self.committed: list[Word] = []  # all final words so far (the caller may trim it)
        self._tail: list[Word] = []

    @property
    def last_end(self) -> int | None:
        return self.committed[-1].end if self.committed else None

    def fresh(self, hyp: Sequence[Word]) -> list[Word]:
        """The part of ``hyp`` that is not committed audio or a repeat of the committed words."""
        words = [w for w in hyp if normalise_word(w.text)]
        if self.last_end is not None:
            words = [w for w in words if w.end > self.last_end + self.tolerance]
            done = [normalise_word(w.text) for w in self.committed[-self.max_ngram:]]
            for n in range(min(len(done), len(words)), 0, -1):
                if [normalise_word(w.text) for w in words[:n]] == done[-n:]:
                    words = words[n:]
                    break
        return words

    def _commit(self, words: Sequence[Word]) -> list[Word]:
        out = []
        for w in words:
            start = w.start if self.last_end is None else max(w.start, self.last_end)
            w = Word(w.text, start, max(w.end, start))
            self.committed.append(w)
            out.append(w)
        return out

    def update(self, hyp: Sequence[Word]) -> tuple[list[Word], list[Word]]:
        new = self.fresh(hyp)
        k = 0
        while (k < len(new) and k < len(self._tail)
               and normalise_word(new[k].text) == normalise_word(self._tail[k].text)):
            k += 1
        final = self._commit(new[:k])
        self._tail = new[k:]
        return final, list(self._tail)

    def finish(self, hyp: Sequence[Word] | None = None) -> list[Word]:
        words = self._tail if hyp is None else self.fresh(hyp)
        self._tail = []
        return self._commit(words)

    def reset(self) -> None:
        """Forget the tail (committed words stay: nothing final is ever repeated)."""
        self._tail = []


# -- the backend ---------------------------------------------------------------------------------
class WhisperAsr:
    """Streamed Whisper with the AsrBackend interface (see the module docstring)."""

    name = "whisper"

    def __init__(self, model_dir=None, clock=None, update_interval_s: float = UPDATE_INTERVAL_S,
                 trim_after_s: float = 6.0, max_buffer_s: float = 10.0, end_silence_s: float = 0.5,
                 preroll_s: float = 0.3, threads: int = 1, model=None, recognise=None):
        from bodyformer.model.speech import whisper_model
        from bodyformer.model.speech.mel import StreamingMel
        from bodyformer.model.speech.modes import StreamingVad

        self.clock = clock or MonotonicClock()
        self._recognise = recognise or whisper_model.recognise
        self._context_for = whisper_model.context_frames_for
        if model is None and recognise is None:
            model = whisper_model.load_model(model_dir, threads)
        self.model = model
        self._update_every = int(update_interval_s * SAMPLE_RATE_HZ)
        self._trim_after = int(trim_after_s * SAMPLE_RATE_HZ)
        self._max_buffer = int(max_buffer_s * SAMPLE_RATE_HZ)
        self._end_silence = int(end_silence_s * SAMPLE_RATE_HZ)
        self._preroll = int(preroll_s * SAMPLE_RATE_HZ)
        self._mel_cls, self._vad_cls = StreamingMel, StreamingVad
        self._timeline = SampleTimeline()
        self._stab = TimedAgreement(tolerance=int(0.05 * SAMPLE_RATE_HZ))
        self.samples_fed = 0
        self.calls = 0          # Whisper transcriptions so far
        self.audio_decoded_s = 0.0
        self._restart()

    # state of one stream (or after reset)
    def _restart(self) -> None:
        self._mel, self._vad = self._mel_cls(), self._vad_cls()
        self._vad_pos = self.samples_fed  # stream sample of the next VAD frame
        self._buf = np.zeros(0, np.float32)
        self._buf_start = self.samples_fed
        self._in_utt = False
        self._last_voiced_end = 0
        self._since_update = 0
        self._prompt_words: list[str] = []
        self._tail_sent: tuple = ()

    def reset(self) -> None:
        self._stab.reset()
        self._restart()

    # -- feeding
    def feed(self, audio: np.ndarray, capture_ns: int) -> list[WordEvent]:
        audio = np.asarray(audio, dtype=np.float32).reshape(-1)
        self._timeline.add(self.samples_fed, int(capture_ns))
        self.samples_fed += audio.size
        self._buf = np.concatenate([self._buf, audio])
        first_voiced = None
        for voiced in self._vad.push_frames(self._mel.push(audio)):
            if voiced:
                if first_voiced is None:
                    first_voiced = self._vad_pos
                self._last_voiced_end = self._vad_pos + FRAME_SAMPLES
            self._vad_pos += FRAME_SAMPLES
        if not self._in_utt:
            if first_voiced is None:
                self._keep_from(self.samples_fed - self._preroll)
                return []
            self._in_utt = True
            self._since_update = 0
            self._keep_from(first_voiced - self._preroll)
        self._since_update += audio.size
        if self.samples_fed - self._last_voiced_end >= self._end_silence:
            return self._end_utterance()
        if self._since_update < self._update_every:
            return []
        self._since_update = 0
        finals, tail = self._stab.update(self._hypothesis())
        self._trim()
        return self._events(finals, tail)

    def flush(self) -> list[WordEvent]:
        return self._end_utterance() if self._in_utt else []

    # -- helpers
    def _keep_from(self, sample: int) -> None:
        cut = int(np.clip(sample - self._buf_start, 0, self._buf.size))
        if cut:
            self._buf = self._buf[cut:]
            self._buf_start += cut

    def _hypothesis(self) -> list[Word]:
        prompt = " ".join(self._prompt_words)[-PROMPT_CHARS:] or None
        words = self._recognise(self.model, self._buf, prompt=prompt,
                                context_frames=self._context_for(self._buf.size))
        self.calls += 1
        self.audio_decoded_s += self._buf.size / SAMPLE_RATE_HZ
        base = self._buf_start
        # no one says more than MAX_WORDS_PER_S: the rest of a longer hypothesis is a loop
        words = words[: int(MAX_WORDS_PER_S * self._buf.size / SAMPLE_RATE_HZ) + 2]
        return [Word(w.text, base + int(round(w.start_s * SAMPLE_RATE_HZ)),
                     base + int(round(w.end_s * SAMPLE_RATE_HZ))) for w in words]

    def _end_utterance(self) -> list[WordEvent]:
        finals = self._stab.finish(self._hypothesis()) if self._buf.size else self._stab.finish([])
        self._in_utt = False
        self._prompt_words = []
        self._keep_from(self.samples_fed - self._preroll)
        return self._events(finals, [])

    def _trim(self) -> None:
        size = self._buf.size
        if size <= self._trim_after:
            return
        inside = [w for w in self._stab.committed if w.end > self._buf_start]
        cut = next((w for w in reversed(inside) if w.text.rstrip().endswith(_SENTENCE_END)), None)
        if cut is None and size > self._max_buffer and inside:
            cut = inside[-1]
        if cut is None and size > self._max_buffer:  # nothing committed in 10 s: keep the newest part
            self._keep_from(self.samples_fed - self._max_buffer)
            return
        if cut is not None:
            self._prompt_words += [w.text for w in inside if w.end <= cut.end]
            self._keep_from(cut.end)
        done = self._stab.committed  # keep what is still in the buffer and the last few words
        keep = min(len(done) - self._stab.max_ngram, sum(w.end <= self._buf_start for w in done))
        if keep > 0:
            del done[:keep]

    def _events(self, finals: list[Word], tail: list[Word]) -> list[WordEvent]:
        now_ns = self.clock.now_ns()
        to_ns = self._timeline.to_ns
        out = [WordEvent(clean_text(w.text), to_ns(w.start), to_ns(w.end), True, now_ns) for w in finals]
        key = tuple((w.text, w.start, w.end) for w in tail)
        if key != self._tail_sent:
            self._tail_sent = key
            out += [WordEvent(clean_text(w.text), to_ns(w.start), to_ns(w.end), False, now_ns) for w in tail]
        return out
