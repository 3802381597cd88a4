"""Composing a clip's motion from real mocap pieces, all blending done in rotation space (slerp).

Layers, bottom to top, for a clip of F frames at 20 fps:

1. **Stance** (Hips rotation, legs, Hips position): one frame of a still stretch, held for the whole
   clip; the Hips stay at x = z = 0 (no drift), so the lower body stands and the root stays put.
2. **Idle** (upper body): still stretches of real clips, slowed down by ``IDLE_SLOWDOWN`` and chained
   with ``IDLE_CROSSFADE_S`` slerp crossfades, then drawn toward the stance's own upper-body pose by
   ``slerp(stance, idle, IDLE_AMPLITUDE)``: calm listening motion (about a third of the speed of the raw
   still stretches), never synthesised from nothing. Silence must be clearly calmer than speech, or a
   model trained on the corpus has no reason to move more while someone talks.
3. **Events** (upper body), in time order: a gesture unit placed so that its stroke frame falls on
   the event's stroke time, blended in as ``slerp(below, unit, gain * envelope)`` where the envelope
   rises over ``FADE_IN_S`` and falls over ``FADE_OUT_S`` (smoothstep). A beat is a short piece of a
   unit around its stroke with a small gain: the same movement attenuated toward the pose below.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bodyformer.model.corpus.mocap import FPS, Skeleton, resample_quats, slerp
from bodyformer.model.corpus.units import GestureUnit, StillStretch

IDLE_CROSSFADE_S = 0.6
IDLE_SLOWDOWN = (2.2, 3.2)   # still stretches play this many times slower
IDLE_AMPLITUDE = 0.4         # idle motion keeps this share of its distance from the stance pose
FADE_IN_S = 0.8
FADE_OUT_S = 0.8


@dataclass
class PlacedUnit:
    unit: GestureUnit
    quats: np.ndarray      # (n, J, 4) after time scaling
    stroke: int            # stroke index inside ``quats``
    start: int             # clip frame of quats[0] (may be negative: cut at the clip's start)
    gain: float

    @property
    def end(self) -> int:
        return self.start + self.quats.shape[0]


def time_scale(quats: np.ndarray, stroke: int, factor: float) -> tuple[np.ndarray, int]:
    """Play a piece ``factor`` times slower (factor > 1 slows it), by slerp resampling."""
    if abs(factor - 1.0) < 1e-9 or quats.shape[0] < 2:
        return quats, stroke
    q, _ = resample_quats(quats, np.zeros((quats.shape[0], 3)), FPS / factor, FPS)
    return q, int(round(stroke * factor))


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def envelope(n: int, stroke: int) -> np.ndarray:
    """Blend weight over a unit: up to 1 before the stroke, down to 0 at the end."""
    t = np.arange(n, dtype=np.float64)
    fade_in = max(1.0, min(FADE_IN_S * FPS, stroke))
    fade_out = max(1.0, min(FADE_OUT_S * FPS, n - 1 - stroke))
    up = smoothstep((t + 1) / fade_in)
    down = smoothstep((n - t) / fade_out)
    return np.minimum(up, down)


def idle_layer(stretches: list[StillStretch], n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """(n_frames, J, 4) calm motion: slowed still stretches chained with slerp crossfades."""
    fade = int(round(IDLE_CROSSFADE_S * FPS))
    out = None
    while out is None or out.shape[0] < n_frames:
        s = stretches[rng.integers(len(stretches))]
        q, _ = time_scale(s.quats, 0, float(rng.uniform(*IDLE_SLOWDOWN)))
        if rng.random() < 0.5:
            q = q[::-1].copy()          # still motion played backwards is still natural
        if out is None:
            out = q
            continue
        k = min(fade, q.shape[0] - 1, out.shape[0] - 1)
        w = smoothstep((np.arange(k) + 1) / (k + 1))
        mixed = slerp(out[-k:], q[:k], w[:, None])
        out = np.concatenate([out[:-k], mixed, q[k:]], axis=0)
    return out[:n_frames]


def compose(skel: Skeleton, n_frames: int, stance: StillStretch, stance_frame: int,
            idle: np.ndarray, placed: list[PlacedUnit]) -> tuple[np.ndarray, np.ndarray]:
    """The clip's (quats (F, J, 4), Hips positions in cm (F, 3))."""
    upper = skel.upper_mask()
    quats = np.broadcast_to(stance.quats[stance_frame], (n_frames,) + stance.quats.shape[1:]).copy()
    quats[:, upper] = slerp(quats[:, upper], idle[:n_frames][:, upper], IDLE_AMPLITUDE)
    hips = stance.hips_cm[stance_frame].copy()
    hips[[0, 2]] = 0.0
    for p in sorted(placed, key=lambda p: (p.start, p.stroke)):
        n = p.quats.shape[0]
        w = envelope(n, p.stroke) * p.gain
        lo, hi = max(0, p.start), min(n_frames, p.end)
        if hi <= lo:
            continue
        seg = slice(lo - p.start, hi - p.start)
        below = quats[lo:hi][:, upper]
        quats[lo:hi, upper] = slerp(below, p.quats[seg][:, upper], w[seg][:, None])
    return quats, np.broadcast_to(hips, (n_frames, 3)).copy()
