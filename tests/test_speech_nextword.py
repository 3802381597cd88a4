"""Next-word prediction from the pocketsphinx trigram LM (model/speech/nextword.py), Decision 8."""

from pathlib import Path

import pytest

from bodyformer.model.speech.nextword import VOCAB_SIZE, NextWordPredictor, prose_from_markdown, split_sentences
from bodyformer.model.speech.transcripts import read_transcript

SHARED = Path(__file__).resolve().parents[2] / "shared"
PAPER = SHARED / "paper" / "bodyformer-paper.md"
TRANSCRIPTS = SHARED / "data" / "fixtures" / "transcripts"


@pytest.fixture(scope="module")
def predictor():
    return NextWordPredictor()


def test_vocabulary_is_ranked_by_frequency(predictor):
    assert len(predictor.vocab) == VOCAB_SIZE
    assert predictor.vocab[0] == "the"
    assert {"and", "you", "know", "going"} <= set(predictor.vocab[:300])
    assert not any(w.startswith("<") for w in predictor.vocab)


def test_predictions_follow_the_history(predictor):
    assert predictor.predict(["the", "new"], 1) == ["york"]
    assert "be" in predictor.predict(["going", "to"], 5)
    top5 = predictor.predict(["I", "don't"], 5)
    assert len(top5) == 5 and len(set(top5)) == 5 and "know" in top5
    assert predictor.predict([], 3) == predictor.predict(["..."], 3)  # nothing usable = sentence start
    assert predictor.predict(["xyzzyq"], 1)[0] in predictor.vocab  # unknown history backs off


def test_predict_sequence_chains_top1(predictor):
    seq = predictor.predict_sequence(["thank"], 3)
    assert len(seq) == 3 and seq[0] == predictor.predict(["thank"], 1)[0] == "you"
    assert seq[1] == predictor.predict(["thank", "you"], 1)[0]
    assert seq[2] == predictor.predict(["thank", "you", seq[1]], 1)[0]


def test_split_sentences():
    assert split_sentences("Hello there. It's me!\n\nNew para") == [["hello", "there"], ["it's", "me"],
                                                                     ["new", "para"]]


@pytest.mark.skipif(not PAPER.is_file() or not TRANSCRIPTS.is_dir(), reason="../shared is not beside the checkout")
def test_accuracy_on_real_text(predictor):
    prose = prose_from_markdown(PAPER.read_text(encoding="utf-8"))
    prose = " ".join(prose.split()[:2000])  # the first 2,000 words keep the test quick
    paper = predictor.evaluate_accuracy([prose])
    # each distinct speech once (the derived TSV and the plain text repeat the Jeremy Howard JSON)
    speech = [" ".join(w.text for w in read_transcript(p)) for p in sorted(TRANSCRIPTS.iterdir())
              if p.suffix in (".tsv", ".json") and "derived" not in p.name]
    spoken = predictor.evaluate_accuracy(speech)
    print(f"\nnext-word accuracy, paper prose: {paper}; transcripts: {spoken}")
    chance = 1 / VOCAB_SIZE
    for acc in (paper, spoken):
        assert acc["n"] > 100
        assert acc["top5"] > acc["top1"] >= 0.05  # observed about 0.11 top-1, 0.22-0.33 top-5
        assert acc["top1"] > 100 * chance


def test_never_guess_leaves_words_out_of_the_vocabulary(predictor):
    # "that" is the plain predictor's top guess after "i think"; left out, the next best stands
    assert predictor.predict(["I", "think"], 1) == ["that"]
    careful = NextWordPredictor(never_guess=["That"])
    assert "that" not in careful.vocab and len(careful.vocab) == VOCAB_SIZE
    guess = careful.predict(["I", "think"], 1)
    assert guess == [w for w in predictor.predict(["I", "think"], 5) if w != "that"][:1]
    assert careful.predict(["that"], 1) == predictor.predict(["that"], 1)  # it may stand in a history


@pytest.mark.skipif(not TRANSCRIPTS.is_dir(), reason="../shared is not beside the checkout")
def test_the_word_track_never_guesses_a_gesture_word(predictor):
    from bodyformer.model.corpus.lexicon import load_lexicon
    from bodyformer.model.speech.wordview import word_track_predictor

    lexicon = load_lexicon()
    track = word_track_predictor()
    words = [w.text for w in read_transcript(TRANSCRIPTS / "trinity_google_asr_jeremy_howard.json")][:300]
    plain_guesses, track_guesses = [], []
    for i in range(len(words)):
        plain_guesses += predictor.predict_sequence(words[:i + 1], 3)
        track_guesses += track.predict_sequence(words[:i + 1], 3)
    assert any(lexicon.lookup(w) for w in plain_guesses)      # the n-gram alone does guess them
    assert not any(lexicon.lookup(w) for w in track_guesses)
