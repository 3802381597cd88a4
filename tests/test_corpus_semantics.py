"""The gesture-semantics measure: its targets, and its rate on ground-truth corpus motion."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bodyformer.model.corpus.lexicon import load_lexicon
from bodyformer.model.corpus.semantics import bvh_positions, fit_templates, semantic_targets, semantics_rate
from bodyformer.model.speech.transcripts import Word

SHARED = Path(__file__).resolve().parents[2] / "shared"
MOCAP = SHARED / "data" / "bandai-namco"


def test_lexicon_maps_the_issue_words_to_mocap_classes():
    lex = load_lexicon()
    assert lex.lookup("Hello,") == "wave" and lex.lookup("goodbye") == "wave"
    assert lex.lookup("Thanks!") == "bow" and lex.lookup("sorry") == "bow"
    assert lex.lookup("yes") == "respond" and lex.lookup("agree") == "respond"
    assert {lex.lookup(w) for w in ("this", "that", "here", "there", "look")} == {"guide"}
    assert {lex.lookup(w) for w in ("hey", "come", "listen")} == {"call"}
    assert {lex.lookup(w) for w in ("great", "everyone", "wow", "huge")} == {"raise"}
    assert lex.lookup("table") is None
    assert lex.class_of_content("wave-left-hand") == "wave" and lex.class_of_content("bye") == "wave"
    assert lex.class_of_content("raise-up-both-hands") == "raise"


def test_targets_are_lexicon_words_at_least_a_second_apart():
    words = [Word("Hello", 0.5, 0.8), Word("everyone", 0.8, 1.3), Word("the", 1.3, 1.4),
             Word("table", 1.4, 1.8), Word("is", 1.8, 1.9), Word("there", 2.0, 2.3), Word("thanks", 2.6, 3.0)]
    got = [(t.gesture_class, t.word, t.onset_s) for t in semantic_targets(words)]
    assert got == [("wave", "Hello", 0.5), ("guide", "there", 2.0)]
    only_bow = semantic_targets(words, classes={"bow"})
    assert [(t.word, t.onset_s) for t in only_bow] == [("thanks", 2.6)]


@pytest.mark.skipif(not MOCAP.is_dir(), reason="../shared/data/bandai-namco (the mocap) is not beside the checkout")
def test_ground_truth_rate_is_far_above_chance_and_unmatched_is_not(tmp_path):
    from bodyformer.model.corpus.tts import load_library
    from bodyformer.model.errors import UserError
    from bodyformer.realtime.cli import main

    try:
        load_library()
    except UserError:
        pytest.skip("espeak-ng is not installed (apt-get install espeak-ng)")
    ds = tmp_path / "ds"
    assert main(["corpus", "build", "--mocap", str(MOCAP), "--out", str(ds), "--seed", "1", "--clips", "20",
                 "--max-mocap", "48", "--clip-seconds", "12", "16"]) == 0
    templates = fit_templates(ds)
    assert set(templates.labels) <= set(load_lexicon().classes)
    gt_hits = gt_n = un_hits = un_n = 0
    chance = []
    for split in ("validation", "test"):
        r = semantics_rate(ds, split=split, templates=templates)
        gt_hits += r["rate"] * r["n"]
        gt_n += r["n"]
        per_clip = r["per_clip"].values()                 # what eval's interval resamples
        assert sum(c["n"] for c in per_clip) == r["n"]
        assert sum(c["hits"] for c in per_clip) == pytest.approx(r["rate"] * r["n"])
        chance.append(r["chance"])
        # Unmatched: every clip's motion replaced by another clip's (shifted by 5 s).
        names = sorted(p.stem for p in (ds / "bvh").glob(f"{split}_*.bvh"))
        others = sorted(p.stem for p in (ds / "bvh").glob("train_*.bvh"))
        motions = {}
        for k, name in enumerate(names):
            pos, joints = bvh_positions(ds / "bvh" / f"{others[k]}.bvh")
            motions[name] = (np.roll(pos, 100, axis=0), joints)
        u = semantics_rate(ds, motions=motions, split=split, templates=templates)
        un_hits += u["rate"] * u["n"]
        un_n += u["n"]
    assert gt_n >= 8
    gt_rate = gt_hits / gt_n
    assert gt_rate >= 0.6 and gt_rate >= 2.5 * max(chance)
    assert un_n > 0 and un_hits / un_n < gt_rate - 0.25
    assert chance == [1 / len(set(templates.labels))] * 2       # the classes the classifier answers

    # Scoring the templates' own split: each window must not find its own template. Motion that
    # is noise scored 1.0 there before (every target at distance ~0 from itself); now far below.
    train = sorted(p.stem for p in (ds / "bvh").glob("train_*.bvh"))
    rng = np.random.default_rng(0)
    noise = {}
    for name in train:
        pos, joints = bvh_positions(ds / "bvh" / f"{name}.bvh")
        noise[name] = (pos.mean(0) + 0.05 * rng.standard_normal(pos.shape), joints)
    r_noise = semantics_rate(ds, motions=noise, split="train", templates=templates)
    r_truth = semantics_rate(ds, split="train", templates=templates)
    assert r_noise["n"] == r_truth["n"] > 0
    assert r_noise["rate"] < r_truth["rate"] - 0.25 and r_truth["rate"] < 1.0
