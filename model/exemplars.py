"""The gesture-exemplar loss (ours, `train --exemplar-weight`): around a lexicon word's onset the
generated motion should look like *some* real gesture of the word's class, not like their average.

Why: the joint loss (eq. 7) is a squared error, and one class has several gestures (a wave is left,
right, both hands or a bye) placed at random by the corpus builder. Speech cannot tell which one the
recording holds, so the least-squares answer is their mean, which looks like none of them to the
nearest-template semantics measure (model/corpus/semantics.py). The variational latent does not pick
one either: its posterior sits on the prior (docs/RESULTS.md, "The latent, memorised clips, and three
hours of paired data", which also measures this term). This term is a soft nearest-neighbour
classification (neighbourhood components analysis, Goldberger et al. 2004) of the generated window
against the ground-truth windows of the training split: the loss is low when the window is close to
any exemplar of the right class and far from the other classes' exemplars, whichever of them it is.

Conventions
  - Poses are the model's normalised space (B, T, D); each dimension is scaled by sqrt of the joint
    loss's weights (`losses.within_clip_weights`), so a per-clip stance counts as little here as there.
  - A window is the 2 * half + 1 frames centred on a lexicon word's onset frame (the first frame of a
    run of the cache's per-frame keyword class, 1..K), flattened; half = 10 frames is the semantics
    measure's +-0.5 s at 20 fps. Onsets are taken greedily, each at least `min_gap` frames after the
    last (the measure's 1 s), and only where the whole window lies on valid frames.
  - Distances are squared Euclidean, averaged over the window's values; a class's logit is the
    log-sum-exp of -distance / tau over its exemplars; tau defaults to the median distance from an
    exemplar to its nearest other exemplar (so the softmax is about as sharp as the data's spacing).
  Pure functions of arrays and tensors; the bank is built once from the training clips.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

WINDOW_HALF_FRAMES = 10
MIN_GAP_FRAMES = 20


def lexicon_onsets(keyword: np.ndarray, valid: np.ndarray | None = None, half: int = WINDOW_HALF_FRAMES,
                   min_gap: int = MIN_GAP_FRAMES) -> list[tuple[int, int]]:
    """[(onset frame, class)] of one sequence's keyword labels (T,) (0 = none), greedily spaced by
    min_gap, each with its whole +-half window inside the sequence and on valid frames."""
    keyword = np.asarray(keyword)
    T = len(keyword)
    ok = np.ones(T, bool) if valid is None else np.asarray(valid, bool)
    out, last = [], -10 ** 9
    for t in range(1, T):
        if keyword[t] > 0 and keyword[t] != keyword[t - 1] and t - last >= min_gap:
            last = t
            if t - half >= 0 and t + half < T and ok[t - half:t + half + 1].all():
                out.append((t, int(keyword[t])))
    return out


def windows(pose: torch.Tensor, batch_idx, onset_idx, half: int, scale: torch.Tensor) -> torch.Tensor:
    """(N, (2 half + 1) D) flattened windows of pose (B, T, D) at (batch_idx[n], onset_idx[n]),
    each dimension multiplied by scale (D,)."""
    offs = torch.arange(-half, half + 1, device=pose.device)
    b = torch.as_tensor(batch_idx, device=pose.device, dtype=torch.long)[:, None]
    t = torch.as_tensor(onset_idx, device=pose.device, dtype=torch.long)[:, None] + offs[None]
    return (pose[b, t] * scale).reshape(len(b), -1)


@dataclass
class ExemplarBank:
    vectors: torch.Tensor      # (M, W) scaled, flattened ground-truth windows
    classes: torch.Tensor      # (M,) long, 1..K
    tau: float
    half: int = WINDOW_HALF_FRAMES

    @property
    def class_ids(self) -> list[int]:
        return sorted(int(c) for c in torch.unique(self.classes))


def build_bank(clips, pose_mean, pose_std, dim_weights, half: int = WINDOW_HALF_FRAMES,
               min_gap: int = MIN_GAP_FRAMES, tau: float | None = None) -> ExemplarBank:
    """The bank of ground-truth windows at the lexicon onsets of `clips` (dicts with "pose" (T, D)
    raw and "keyword" (T,)); raises ValueError when there are fewer than two or only one class."""
    scale = torch.sqrt(torch.as_tensor(dim_weights, dtype=torch.float32))
    vecs, classes = [], []
    for c in clips:
        if c.get("pose") is None or c.get("keyword") is None:
            continue
        found = lexicon_onsets(c["keyword"], half=half, min_gap=min_gap)
        if not found:
            continue
        pose = torch.as_tensor((np.asarray(c["pose"]) - pose_mean) / pose_std, dtype=torch.float32)[None]
        t = [f[0] for f in found]
        vecs.append(windows(pose, [0] * len(t), t, half, scale))
        classes += [f[1] for f in found]
    if len(classes) < 2 or len(set(classes)) < 2:
        raise ValueError("the training clips hold fewer than two lexicon words with motion, or one class only")
    vectors = torch.cat(vecs)
    if tau is None:
        d2 = torch.cdist(vectors, vectors).pow(2) / vectors.shape[1]
        d2.fill_diagonal_(float("inf"))
        tau = float(d2.min(1).values.median())
    return ExemplarBank(vectors, torch.as_tensor(classes, dtype=torch.long), float(tau), half)


def class_logits(window_vectors: torch.Tensor, bank: ExemplarBank) -> torch.Tensor:
    """(N, K) soft nearest-neighbour class logits of (N, W) windows, columns in bank.class_ids order."""
    d2 = torch.cdist(window_vectors, bank.vectors).pow(2) / window_vectors.shape[1]
    scores = -d2 / bank.tau
    cols = [torch.logsumexp(scores[:, bank.classes == c], dim=1) for c in bank.class_ids]
    return torch.stack(cols, dim=1)


def exemplar_loss(pred: torch.Tensor, keyword: torch.Tensor, valid: torch.Tensor, bank: ExemplarBank,
                  scale: torch.Tensor, min_gap: int = MIN_GAP_FRAMES) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(cross-entropy of the windows' soft nearest-neighbour class, share classified right, windows)
    for predicted poses (B, T, D) at the lexicon onsets of keyword (B, T); zero without onsets."""
    kw, ok = keyword.detach().cpu().numpy(), valid.detach().cpu().numpy()
    ids = {c: i for i, c in enumerate(bank.class_ids)}
    b_idx, t_idx, target = [], [], []
    for b in range(kw.shape[0]):
        for t, c in lexicon_onsets(kw[b], ok[b], bank.half, min_gap):
            if c in ids:
                b_idx.append(b)
                t_idx.append(t)
                target.append(ids[c])
    if not target:
        zero = pred.sum() * 0.0
        return zero, zero.detach(), 0
    logits = class_logits(windows(pred, b_idx, t_idx, bank.half, scale), bank)
    target_t = torch.as_tensor(target, device=pred.device)
    loss = torch.nn.functional.cross_entropy(logits, target_t)
    acc = (logits.argmax(1) == target_t).float().mean()
    return loss, acc.detach(), len(target)
