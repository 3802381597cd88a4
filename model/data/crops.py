"""Training crops: the windows `bodyformer train` draws from the cache, their augmentations, and the
keyword spotter's spliced sequences (--keyword-splice, --keyword-data)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bodyformer.model.data.cache import TrainingData
from bodyformer.model.errors import UserError

# --keyword-splice: a spotter sequence is cut from pieces of random training clips, each piece
# KEYWORD_PIECE_FRAMES long (uniform, end exclusive) and starting 0 .. KEYWORD_PIECE_LEAD - 1 frames
# before a word onset (the start of a lexicon word's label run, or of speech after silence)
KEYWORD_PIECE_FRAMES = (10, 60)
KEYWORD_PIECE_LEAD = 4
# --keyword-data: the share of spliced pieces cut from the keyword corpus (`corpus keywords`), the rest
# from the training clips (measured with a probe of the spotter alone: 0.5 named 85 % of the test
# split's lexicon words from their first 8 frames, against 74 % without it; docs/RESULTS.md)
KEYWORD_DATA_SHARE = 0.5


def _augment_mel(speech: np.ndarray, mel_dim: int, rng: np.random.Generator, babble_mel) -> np.ndarray:
    """``--augment``: the feature-domain chain of model/augment.py on the crop's raw log-mel columns.

    Room (RT60 0.2-0.8 s), noise (white / pink / babble from another training clip's mel, 0-30 dB SNR),
    device band (telephone / laptop) and gain (+-12 dB), each drawn per crop; tempo and pitch have no
    honest feature-domain form and are not applied. Word features, modes and poses are untouched."""
    from bodyformer.model import augment as A

    spec = A.draw_spec(rng, babble=babble_mel is not None, time_and_pitch=False)
    out = speech.copy()
    out[:, :mel_dim] = A.augment_log_mel(speech[:, :mel_dim], spec, rng, babble_mel)
    return out


def word_noise(words: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``--word-noise``: add N(0, sigma^2) to the z-scored word features, one draw per word.

    words: (T, D) z-scored word columns of a crop; a word is a run of frames with the same vector, so
    the noise is constant over a word (a word seen in another context moves as a whole). The caller
    keeps frames without a word as they were. Returns a new array."""
    out = words.copy()
    if sigma <= 0 or words.shape[0] == 0:
        return out
    change = np.ones(words.shape[0], bool)
    change[1:] = np.any(words[1:] != words[:-1], axis=1)
    word_id = np.cumsum(change) - 1
    noise = rng.normal(0.0, sigma, (int(word_id[-1]) + 1, words.shape[1])).astype(np.float32)
    return out + noise[word_id]


def piece_onsets(keyword: np.ndarray, modes: np.ndarray) -> np.ndarray:
    """Frames where a piece of a spliced spotter sequence may begin: frame 0, each start of a lexicon
    word's label run (keyword changes to a class > 0) and each start of speech after silence (mode 0
    -> speaking)."""
    k, m = np.asarray(keyword), np.asarray(modes)
    word = np.flatnonzero((k[1:] > 0) & (k[1:] != k[:-1])) + 1
    speech = np.flatnonzero((m[1:] > 0) & (m[:-1] == 0)) + 1
    return np.unique(np.concatenate([[0], word, speech])).astype(np.int64)


def splice_pieces(sources: list, seq_frames: int, rng: np.random.Generator, augment_piece=None,
                  extra: list = (), extra_share: float = 0.0):
    """--keyword-splice: one spotter training sequence of seq_frames frames made of pieces of random
    clips, each starting just before a word onset, so that the spotter hears each word after some
    other clip's context and cannot name the class from the sentence it was recorded in (trained on
    whole sentences it learns them: 97 % on training sentences, 58 % on new ones).

    sources: (speech (T, D) raw, keyword (T,) labels, onsets from piece_onsets) per clip;
    augment_piece(piece) -> piece, optional, is applied to each piece (a room, a device per piece);
    extra: more sources of the same form (--keyword-data), each piece drawn from them with probability
    extra_share (no draw is made without them, so the sequence is then as before).
    Returns (speech (seq_frames, D) raw, keyword (seq_frames,)): the pieces back to back."""
    lo, hi = KEYWORD_PIECE_FRAMES
    parts, labels, n = [], [], 0
    while n < seq_frames:
        pool = extra if len(extra) and rng.random() < extra_share else sources
        speech, keyword, onsets = pool[int(rng.integers(len(pool)))]
        start = max(0, int(rng.choice(onsets)) - int(rng.integers(0, KEYWORD_PIECE_LEAD)))
        piece = speech[start:start + int(rng.integers(lo, hi))]
        if not len(piece):
            continue
        parts.append(augment_piece(piece) if augment_piece is not None else piece)
        labels.append(keyword[start:start + len(piece)])
        n += len(piece)
    return (np.concatenate(parts)[:seq_frames].astype(np.float32),
            np.concatenate(labels)[:seq_frames].astype(np.int64))


def keyword_data_sources(dataset, speech_mean: np.ndarray, mel_dim: int, classes: list) -> list:
    """--keyword-data: the clips of a keyword corpus (`bodyformer corpus keywords`: wav/ + tsv/) as
    splice sources (speech (T, D) raw, keyword (T,), onsets): the log-mel in the mel columns, the
    other columns at the training mean (the spotter reads only the mel), labels as `prepare` makes them
    (prepare.keyword_frames; `classes`, the cache's keyword_classes, must be the lexicon's), pieces
    starting at frame 0 and at each lexicon word."""
    from bodyformer.model.data.prepare import keyword_frames
    from bodyformer.model.speech.audio import SAMPLE_RATE_HZ, read_wav
    from bodyformer.model.speech.mel import log_mel
    from bodyformer.model.speech.transcripts import read_transcript

    from bodyformer.model.corpus.lexicon import load_lexicon

    wavs = sorted((Path(dataset) / "wav").glob("*.wav"))
    if not wavs:
        raise UserError(f"--keyword-data {dataset} has no wav/*.wav; make it with `bodyformer corpus keywords`.")
    lexicon_classes = load_lexicon().classes           # what keyword_frames numbers from 1
    if list(classes) != list(lexicon_classes):
        raise UserError(f"--keyword-data labels the lexicon's classes ({', '.join(lexicon_classes)}) but the "
                        f"cache's are {', '.join(classes) or 'none'}; prepare the cache with today's lexicon.")
    sources = []
    for wav in wavs:
        tsv = wav.parent.parent / "tsv" / f"{wav.stem}.tsv"
        if not tsv.is_file():
            raise UserError(f"--keyword-data: {wav.name} has no transcript {tsv}.")
        audio, sr = read_wav(wav)
        if sr != SAMPLE_RATE_HZ:
            raise UserError(f"--keyword-data: {wav} is {sr} Hz; the keyword corpus is {SAMPLE_RATE_HZ} Hz.")
        mel = log_mel(audio)
        speech = np.tile(np.asarray(speech_mean, np.float32), (len(mel), 1))
        speech[:, :mel_dim] = mel
        keyword, _ = keyword_frames(read_transcript(tsv), len(mel))
        sources.append((speech, keyword, piece_onsets(keyword, np.zeros(len(mel), np.int64))))
    return sources


def crop_dataset(data: TrainingData, clips: list, seq_frames: int, seed: int, augment: float = 0.0,
                  word_sigma: float = 0.0, word_dropout: float = 0.0, keyword_splice: float = 0.0,
                  keyword_extra: list = ()):
    import torch

    class Crops(torch.utils.data.Dataset):
        """Windows of seq_frames (hop seq_frames/2, jittered per epoch), normalised, padded."""

        def __init__(self):
            self.hop = max(1, seq_frames // 2)
            self.epoch = 0
            self.items = []
            for ci, c in enumerate(clips):
                T = len(c["modes"])
                for s in range(0, max(1, T - seq_frames + 1), self.hop):
                    self.items.append((ci, s))
            self.speech_dim, self.pose_dim = data.speech_dim, data.pose_dim
            self.splice_sources = [(c["speech"], c["keyword"], piece_onsets(c["keyword"], c["modes"]))
                                   for c in clips if c["has_speech"] and c.get("keyword") is not None] \
                if keyword_splice > 0 else []

        def set_epoch(self, epoch: int):
            self.epoch = int(epoch)

        def __len__(self):
            return len(self.items)

        def __getitem__(self, idx):
            ci, s = self.items[idx]
            c = clips[ci]
            T = len(c["modes"])
            rng = np.random.default_rng([seed, self.epoch, idx])
            s = int(min(max(0, T - seq_frames), s + rng.integers(0, self.hop)))
            e = min(T, s + seq_frames)
            n, S = e - s, seq_frames
            speech = np.zeros((S, self.speech_dim), np.float32)
            pose = np.zeros((S, self.pose_dim), np.float32)
            prev = np.zeros((S, self.pose_dim), np.float32)
            far = None
            if c["has_speech"]:
                raw = c["speech"][s:e]
                if augment > 0 and rng.random() < augment:
                    arng = np.random.default_rng([seed, self.epoch, idx, 7])
                    donors = [k for k, d in enumerate(clips) if d["has_speech"] and k != ci]
                    babble = clips[donors[arng.integers(len(donors))]]["speech"][:, :27] if donors else None
                    raw = _augment_mel(raw, 27, arng, babble)
                speech[:n] = (raw - data.speech_mean) / data.speech_std
                if c.get("speech_far") is not None:     # same (augmented) audio, the far word view
                    far = speech.copy()
                    far[:n, 27:] = (c["speech_far"][s:e, 27:] - data.speech_mean[27:]) / data.speech_std[27:]
                dropped = word_dropout > 0 and \
                    np.random.default_rng([seed, self.epoch, idx, 13]).random() < word_dropout
                if dropped:
                    # no recognised word reaches this crop (as at 50 ms lookahead, where words come late):
                    # the words' raw features are zero, as on frames without a word
                    no_word = -data.speech_mean[27:] / data.speech_std[27:]
                    speech[:n, 27:] = no_word
                    if far is not None:
                        far[:n, 27:] = no_word
                if word_sigma > 0 and not dropped:     # noise on dropped words would show where they were
                    present = np.any(raw[:, 27:] != 0, axis=1)
                    noisy = word_noise(speech[:n, 27:], word_sigma, np.random.default_rng([seed, self.epoch, idx, 11]))
                    speech[:n, 27:][present] = noisy[present]
            if c["has_pose"]:
                p = (c["pose"][max(0, s - 1):e] - data.pose_mean) / data.pose_std
                pose[:n] = p[-n:]
                if s > 0:
                    prev[:n] = p[:n]
                else:
                    prev[1:n] = p[:n - 1]
            if far is None:
                far = speech
            modes = np.zeros(S, np.int64)
            tprime = np.zeros(S, np.int64)
            modes[:n], tprime[:n] = c["modes"][s:e], c["tprime"][s:e]
            valid = np.zeros(S, bool)
            valid[:n] = True
            lexicon = np.zeros(S, np.float32)
            if "lexicon" in c:
                lexicon[:n] = c["lexicon"][s:e]
            keyword = np.zeros(S, np.int64)
            if c.get("keyword") is not None:
                keyword[:n] = c["keyword"][s:e]
            is_start = np.zeros(S, bool)
            is_start[0] = s == 0
            item = {"speech": speech, "pose": pose, "prev_pose": prev, "modes": modes,
                    "tprime": tprime, "valid": valid, "is_start": is_start, "lexicon": lexicon,
                    "keyword": keyword, "speech_far": far}
            if self.splice_sources:
                item["splice_speech"], item["splice_keyword"] = self._spliced(idx)
            return item

        def _spliced(self, idx):
            """The item's spliced spotter sequence (splice_pieces), normalised; each piece augmented
            with probability `augment`, as crops are."""
            srng = np.random.default_rng([seed, self.epoch, idx, 17])

            def augment_piece(piece):
                if augment > 0 and srng.random() < augment:
                    donor = self.splice_sources[int(srng.integers(len(self.splice_sources)))][0]
                    return _augment_mel(piece, 27, srng, donor[:, :27])
                return piece
            raw, keyword = splice_pieces(self.splice_sources, seq_frames, srng, augment_piece,
                                         keyword_extra, KEYWORD_DATA_SHARE)
            return (raw - data.speech_mean) / data.speech_std, keyword

    return Crops()
