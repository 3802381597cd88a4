"""Gesture semantics: does the motion around a lexicon word look like that word's gesture class?

The rule, all defined here:

- **Targets.** In a transcript, the lexicon words (``lexicon.json``) taken greedily in time order, each
  at least ``MIN_GAP_S`` after the previous target (``semantic_targets``). The corpus builder gives every
  target a gesture unit of its class, so ground truth answers them by construction.
- **Window feature.** World positions (metres) of head, forearms and hands relative to the Hips, over
  ``onset - WINDOW_S`` ... ``onset + WINDOW_S`` at 20 fps, every second frame, flattened.
- **Templates.** Every target window of the ground-truth training split, labelled with its word's class
  (with a corpus manifest, only targets the builder placed a unit on). Class means were tried and lose to
  this on held-out ground truth (a class such as ``wave`` has several shapes: left, right, both hands,
  bye): on the 1-hour corpus, nearest single window 0.86, nearest (class, mocap content) mean 0.51.
- **Decision.** A window's class is the class of its nearest template (Euclidean, 1-nearest neighbour),
  leaving out the templates of the clip being scored: scoring the training split itself, each window
  would otherwise find its own template (distance ~0) and any motion there would score 1. The rate
  is the fraction of targets classified as their word's class; chance is 1 / number of template
  classes (what the classifier can answer), and the rate of always answering the commonest class is
  reported beside it.

Check it on ground truth first (``semantics_rate(dataset)`` with no motions): the rate must be far above
chance there, or the measure means nothing for a model.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bodyformer.model.corpus.lexicon import Lexicon, load_lexicon
from bodyformer.model.errors import UserError

FPS = 20
WINDOW_S = 0.5
MIN_GAP_S = 1.0
FEATURE_JOINTS = ("Head", "LowerArm_L", "Hand_L", "LowerArm_R", "Hand_R")
ROOT_JOINT = "Hips"


@dataclass(frozen=True)
class Target:
    gesture_class: str
    word: str
    onset_s: float


def semantic_targets(words, lexicon: Lexicon | None = None, classes=None,
                     min_gap_s: float = MIN_GAP_S) -> list[Target]:
    """Lexicon words (objects with .text, .start_s, or (text, start, end) tuples) spaced >= min_gap_s."""
    lexicon = lexicon or load_lexicon()
    out: list[Target] = []
    last = -1e9
    for w in words:
        text, start = (w.text, w.start_s) if hasattr(w, "text") else (w[0], w[1])
        cls = lexicon.lookup(text)
        if cls is None or (classes is not None and cls not in classes):
            continue
        if start - last >= min_gap_s:
            out.append(Target(cls, text, float(start)))
            last = start
    return out


def window_feature(positions_m: np.ndarray, joint_names: list[str], onset_s: float,
                   fps: float = FPS) -> np.ndarray | None:
    """The flattened feature of the window around onset_s, or None when it leaves the clip."""
    idx = [joint_names.index(n) for n in FEATURE_JOINTS]
    root = joint_names.index(ROOT_JOINT)
    half = int(round(WINDOW_S * fps))
    centre = int(round(onset_s * fps))
    lo, hi = centre - half, centre + half + 1
    if lo < 0 or hi > positions_m.shape[0]:
        return None
    rel = positions_m[lo:hi, idx] - positions_m[lo:hi, root][:, None]
    return rel[::2].reshape(-1)


@dataclass
class Templates:
    labels: list[str]          # gesture class of each template
    names: list[str]           # where each template comes from (clip@onset:content)
    vectors: np.ndarray        # (T, D)

    def classify(self, feature: np.ndarray, leave_out: str | None = None) -> str:
        """The class of the nearest template; `leave_out`: a clip whose own templates do not count."""
        d = np.linalg.norm(self.vectors - feature[None], axis=1)
        if leave_out is not None:
            own = np.array([n.startswith(f"{leave_out}@") for n in self.names])
            if own.all():
                raise ValueError(f"every template comes from {leave_out}: nothing to compare it with")
            d[own] = np.inf
        return self.labels[int(np.argmin(d))]


def bvh_positions(path: Path) -> tuple[np.ndarray, list[str]]:
    """World joint positions (F, J, 3) in metres and joint names, from a BVH of the corpus's skeleton."""
    from bodyformer.model.corpus.mocap import forward_positions_m, motion_to_quats, parse_bvh

    skel, _, motion = parse_bvh(Path(path))
    skel.root_joint = skel.index(ROOT_JOINT) if ROOT_JOINT in skel.names else 0
    quats, pos, _ = motion_to_quats(skel, motion)
    return forward_positions_m(skel, quats, pos[:, skel.root_joint]), list(skel.names)


def _manifest(dataset: Path) -> dict | None:
    p = Path(dataset) / "manifest.json"
    return json.loads(p.read_text()) if p.exists() else None


def _clips(dataset: Path, split: str) -> list[str]:
    man = _manifest(dataset)
    if man is not None:
        return [c["name"] for c in man["clips"] if c["split"] == split]
    return sorted(p.stem for p in (Path(dataset) / "tsv").glob("*.tsv") if p.stem.startswith(split))


def _content_of(source: str) -> str:
    parts = source.split("_")
    return parts[1] if len(parts) >= 3 else source


def fit_templates(dataset, split: str = "train", lexicon: Lexicon | None = None) -> Templates:
    """Templates from the ground-truth motion of a split (see the module's rule)."""
    from bodyformer.model.speech.transcripts import read_transcript

    dataset = Path(dataset)
    lexicon = lexicon or load_lexicon()
    man = _manifest(dataset)
    events = {c["name"]: c["events"] for c in man["clips"]} if man else {}
    labels: list[str] = []
    names: list[str] = []
    vectors: list[np.ndarray] = []
    for name in _clips(dataset, split):
        pos, joint_names = bvh_positions(dataset / "bvh" / f"{name}.bvh")
        by_onset = {round(e["word_onset_s"], 3): e for e in events.get(name, []) if e["kind"] == "lexicon"}
        for t in semantic_targets(read_transcript(dataset / "tsv" / f"{name}.tsv"), lexicon):
            f = window_feature(pos, joint_names, t.onset_s)
            if f is None:
                continue
            ev = by_onset.get(round(t.onset_s, 3))
            if man is not None and ev is None:
                continue                      # a word the builder had no unit for
            labels.append(t.gesture_class)
            names.append(f"{name}@{t.onset_s:.3f}:{_content_of(ev['source']) if ev else t.word}")
            vectors.append(f)
    if not vectors:
        raise UserError(f"{dataset}: no lexicon words with motion in its {split} split to make "
                        "gesture-semantics templates from; build the corpus with more clips.")
    return Templates(labels, names, np.stack(vectors))


def semantics_rate(dataset, motions: dict | None = None, split: str = "test",
                   templates: Templates | None = None, lexicon: Lexicon | None = None) -> dict:
    """The gesture-semantics rate on a split.

    ``motions`` maps clip name -> (positions_m (F, J, 3) at 20 fps, joint names); clips missing from it
    are skipped. ``None`` measures the ground truth (the dataset's own BVH files).
    """
    from bodyformer.model.speech.transcripts import read_transcript

    dataset = Path(dataset)
    lexicon = lexicon or load_lexicon()
    templates = templates or fit_templates(dataset, "train", lexicon)
    known = set(templates.labels)
    hits, total = 0, 0
    per_class: dict[str, list[int]] = {}
    per_clip: dict[str, list[int]] = {}
    confusion: dict[str, dict[str, int]] = {}
    for name in _clips(dataset, split):
        if motions is None:
            pos, names = bvh_positions(dataset / "bvh" / f"{name}.bvh")
        elif name in motions:
            pos, names = motions[name]
        else:
            continue
        for t in semantic_targets(read_transcript(dataset / "tsv" / f"{name}.tsv"), lexicon, classes=known):
            f = window_feature(np.asarray(pos), list(names), t.onset_s)
            if f is None:
                continue
            guess = templates.classify(f, leave_out=name)
            ok = int(guess == t.gesture_class)
            hits += ok
            total += 1
            per_clip.setdefault(name, [0, 0])
            per_clip[name][0] += ok
            per_clip[name][1] += 1
            per_class.setdefault(t.gesture_class, [0, 0])
            per_class[t.gesture_class][0] += ok
            per_class[t.gesture_class][1] += 1
            confusion.setdefault(t.gesture_class, {}).setdefault(guess, 0)
            confusion[t.gesture_class][guess] += 1
    n_classes = len(known)
    majority = max((v[1] for v in per_class.values()), default=0)
    return {
        "rate": hits / total if total else float("nan"),
        "n": total,
        "chance": 1.0 / n_classes if n_classes else float("nan"),
        "majority_rate": majority / total if total else float("nan"),
        "per_class": {c: {"rate": v[0] / v[1], "n": v[1]} for c, v in sorted(per_class.items())},
        "per_clip": {c: {"hits": v[0], "n": v[1]} for c, v in per_clip.items()},
        "confusion": confusion,
    }
