"""Next-word prediction from the trigram LM shipped in the pocketsphinx wheel (DESIGN Decision 8).

pocketsphinx 5.1.1's ``NGramModel`` can score a word after a history but cannot list the
continuations of a history, so the predictor scores every word of a restricted vocabulary:

- The LM is ``en-us.lm.bin`` in ``pocketsphinx.get_model_path()/en-us``; it is a trigram model,
  so only the last ``HISTORY_WORDS`` = 2 words of the history matter.
- ``NGramModel.prob([word, prev1, prev2])`` takes the word first and the history newest first, at
  most 3 words in all; its result is a log probability (pocketsphinx log base), only compared here.
  The empty history is scored as the start of a sentence (``<s>``).
- The vocabulary is the words of the pronunciation dictionary ``cmudict-en-us.dict`` (also in the
  wheel) that the LM knows, ranked by unigram probability, the ``VOCAB_SIZE`` = 3,000 most frequent.
  A top-1 over them is 3,000 ``prob`` calls, about 2 ms; results are cached by history.
- ``NGramModel.write(..., "arpa")`` crashes in this version and is never used.

History words are normalised with ``normalise_word``; words the LM does not know are kept (the LM
backs off to shorter histories for them). ``never_guess`` words are left out of the vocabulary: they
may stand in a history but are never predicted (the word track's predictor leaves out the gesture
lexicon, model/speech/wordview.py ``word_track_predictor``).
"""

from __future__ import annotations

import re
from collections import OrderedDict
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from bodyformer.model.errors import UserError
from bodyformer.model.speech.transcripts import normalise_word

VOCAB_SIZE = 3000
HISTORY_WORDS = 2
SENTENCE_START = "<s>"
_UNKNOWN_SCORE = -536870912  # what prob() returns for a word the LM does not contain
_CACHE_SIZE = 50_000


def lm_dir() -> Path:
    try:
        import pocketsphinx
    except ImportError:
        raise UserError("the package pocketsphinx is not installed; run `pip install pocketsphinx==5.1.1`.") from None
    return Path(pocketsphinx.get_model_path()) / "en-us"


class NextWordPredictor:
    """Top-k next words after a history, from the pocketsphinx trigram LM."""

    def __init__(self, vocab_size: int = VOCAB_SIZE, lm_path=None, dict_path=None,
                 never_guess: Iterable[str] = ()):
        from pocketsphinx import NGramModel

        base = lm_dir()
        lm_path = Path(lm_path) if lm_path else base / "en-us.lm.bin"
        dict_path = Path(dict_path) if dict_path else base / "cmudict-en-us.dict"
        for p in (lm_path, dict_path):
            if not p.is_file():
                raise UserError(f"{p}: the pocketsphinx language model file is missing; "
                                "reinstall pocketsphinx==5.1.1.")
        self._lm = NGramModel.readfile(str(lm_path))
        self.never_guess = frozenset(n for n in (normalise_word(w) for w in never_guess) if n)
        self.vocab = self._rank_vocab(dict_path, int(vocab_size))
        self._cache: OrderedDict[tuple[str, ...], list[str]] = OrderedDict()

    def _rank_vocab(self, dict_path: Path, size: int) -> list[str]:
        words = set()
        with open(dict_path, encoding="utf-8", errors="replace") as f:
            for line in f:
                head = line.split(" ", 1)[0].split("(", 1)[0].strip()
                if head and not head.startswith("<"):
                    words.add(head)
        scored = [(self._lm.prob([w]), w) for w in words]
        scored = [(s, w) for s, w in scored if s > _UNKNOWN_SCORE and w not in self.never_guess]
        scored.sort(key=lambda sw: (-sw[0], sw[1]))
        return [w for _, w in scored[:size]]

    @staticmethod
    def _history_key(history: Sequence[str]) -> tuple[str, ...]:
        norm = [n for n in (normalise_word(w) for w in history) if n]
        if not norm:
            return (SENTENCE_START,)
        tail = norm[-HISTORY_WORDS:]
        if len(tail) < HISTORY_WORDS and len(norm) == len(tail):
            tail = [SENTENCE_START] + tail  # the whole history is known: it began a sentence
        return tuple(reversed(tail))  # newest first, as NGramModel.prob wants

    def scores(self, history: Sequence[str]) -> np.ndarray:
        """Log-probability score of each vocabulary word after ``history``."""
        key = list(self._history_key(history))
        prob = self._lm.prob
        return np.fromiter((prob([w] + key) for w in self.vocab), dtype=np.int64, count=len(self.vocab))

    def predict(self, history: Sequence[str], k: int = 1) -> list[str]:
        """The k most likely next words after ``history`` (best first)."""
        key = self._history_key(history)
        cached = self._cache.get(key)
        if cached is None or len(cached) < k:
            s = self.scores(history)
            n = max(k, 5)
            top = np.argpartition(-s, min(n, s.size - 1))[:n]
            top = top[np.lexsort((top, -s[top]))]
            cached = [self.vocab[i] for i in top]
            self._cache[key] = cached
            if len(self._cache) > _CACHE_SIZE:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return cached[:k]

    def predict_sequence(self, history: Sequence[str], n: int = 3) -> list[str]:
        """n words, each the top-1 after the history extended by the words predicted before it."""
        seq: list[str] = []
        hist = list(history)
        for _ in range(n):
            w = self.predict(hist, 1)[0]
            seq.append(w)
            hist.append(w)
        return seq

    def evaluate_accuracy(self, texts: Iterable[str]) -> dict:
        """Top-1/top-5 accuracy of predicting each word from the words before it in its sentence.

        Each text is split into sentences at ``.``, ``?`` and ``!``; the history restarts at each
        sentence. Every word counts, including words outside the vocabulary (always a miss).
        """
        top1 = top5 = n = 0
        for text in texts:
            for sentence in split_sentences(text):
                for i, target in enumerate(sentence):
                    guesses = self.predict(sentence[:i], 5)
                    top1 += guesses[0] == target
                    top5 += target in guesses
                    n += 1
        return {"top1": top1 / n if n else 0.0, "top5": top5 / n if n else 0.0, "n": n}


_SENTENCE_SPLIT = re.compile(r"(?<=[.?!])\s+|\n\s*\n")


def split_sentences(text: str) -> list[list[str]]:
    """Normalised word lists, one per sentence (split at . ? ! followed by space, or blank lines)."""
    out = []
    for chunk in _SENTENCE_SPLIT.split(text):
        words = [n for n in (normalise_word(w) for w in chunk.split()) if n]
        if words:
            out.append(words)
    return out


def prose_from_markdown(markdown: str) -> str:
    """The running prose of a markdown document: no headings, tables, math, links, images or code."""
    text = re.sub(r"\$\$.*?\$\$", " ", markdown, flags=re.S)
    text = re.sub(r"\$[^$\n]*\$", " ", text)
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    text = re.sub(r"!\[[^\]]*\]\([^)]*\)", " ", text)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = re.sub(r"<[^>]*>", " ", text)
    text = re.sub(r"\([^()]*\d{4}[^()]*\)", " ", text)  # citations such as (Vaswani et al. 2017)
    text = re.sub(r"\[[^\]]*\d{4}[^\]]*\]", " ", text)  # and [McFee et al. 2015]
    paragraphs = []
    for para in re.split(r"\n\s*\n", text):
        para = para.strip()
        if not para or para[0] in "#|-*>" or len(para.split()) < 8:
            continue
        paragraphs.append(" ".join(para.split()))
    return "\n\n".join(paragraphs)
