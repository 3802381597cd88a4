"""Masks, caches and the streaming generator (Decision 2, 3, 9).

Masks (boolean, True = may attend; query frame i, key frame j; W = window, L = lookahead):
    streaming   encoder self-attention  i-W < j <= i       (itself and W-1 past frames, every layer)
                decoder self-attention  i-W < j <= i       (decoder input i is pose i-1)
                decoder cross-attention i-W < j <= i+L     (the only future a pose sees)
    offline     encoder self-attention  all j              (the paper's whole-clip model)
                decoder self-attention  j <= i
                decoder cross-attention all j
So pose t can be emitted as soon as encoder state t+L exists: latency = L + 1 frames + compute.
With the config's `relative_bias`, every mask is float instead: head h adds -slope_h * |i - j| to
an allowed key's score and -inf to a hidden one (bodyformer.relative_slopes); the band is the same.

Caching: every encoder layer keeps the keys/values of its last W-1 frames; every decoder layer keeps
its self-attention keys/values of the last W-1 poses and the cross-attention keys/values of the
encoder states that a later pose can still see. Both are bounded, so an unbounded stream costs the
same at frame 100,000 as at frame 1,000; the only growing number is the absolute frame index t that
GPE takes (training covers t < 2^20 through random start offsets, Decision 3).
A step's masks depend only on how far its keys start from its queries and on their counts, so
`StepMasks` makes each once: with full caches every frame asks for the same three.

The StreamingGenerator is sans-I/O: feed it normalised speech frames, get normalised poses back.
Inputs and outputs are in the model's normalised space (speech and pose already divided by the
checkpoint's statistics); de-normalising and I/O belong to the caller.

eta (Decision 9): in streaming, eta is drawn from the prior at the first frame and at every change
from NS to speaking (mode goes from 0 to non-zero), from one torch.Generator seeded with `seed`, in frame order.
The pose at frame t uses the eta of frame t. The offline mask draws once per clip.
`variety` scales each draw's spread around the prior's mean (model/variety.py).

End of stream: `finish()` (and `generate`) pads the speech with L frames of zeros (the normalised
mean) that repeat the last mode and t', so the last L poses can be decoded.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch

from bodyformer.model.bodyformer import BodyFormer, Frames
from bodyformer.model.variety import DEFAULT_VARIETY


# -- masks -----------------------------------------------------------------------------------

def band_mask(q_idx: torch.Tensor, k_idx: torch.Tensor, past: int | None, future: int | None,
              slopes: torch.Tensor | None = None):
    """(Tq, Tk) bool: key j allowed for query i when i - past <= j <= i + future (None: unbounded).

    With `slopes` (H,): the float mask (1, H, Tq, Tk) of the same band, -slope_h * |i - j| inside
    and -inf outside."""
    diff = k_idx[None, :] - q_idx[:, None]
    allowed = torch.ones_like(diff, dtype=torch.bool)
    if past is not None:
        allowed &= diff >= -past
    if future is not None:
        allowed &= diff <= future
    if slopes is None:
        return allowed
    bias = -slopes.to(diff.device)[:, None, None] * diff.abs().to(torch.float32)[None]
    return bias.masked_fill(~allowed[None], float("-inf"))[None]


class StepMasks:
    """`band_mask` for a stream's step: C queries from frame q0 and n_k keys from frame k0, both
    contiguous. The mask depends only on k0 - q0 and the sizes, so once the caches are full a
    stream asks for the same few masks every frame: they are made once and kept (at most
    MAX_KEPT, forgotten all at once beyond that, as while the caches fill)."""

    MAX_KEPT = 256

    def __init__(self, slopes: torch.Tensor | None, device=None):
        self.slopes = slopes
        self.device = device
        self.kept: dict[tuple, torch.Tensor] = {}

    def __call__(self, q0: int, n_q: int, k0: int, n_k: int, past: int | None, future: int | None):
        key = (k0 - q0, n_q, n_k, past, future)
        mask = self.kept.get(key)
        if mask is None:
            if len(self.kept) >= self.MAX_KEPT:
                self.kept.clear()
            mask = band_mask(torch.arange(n_q), torch.arange(k0 - q0, k0 - q0 + n_k), past, future,
                             self.slopes).to(self.device)
            self.kept[key] = mask
        return mask


def hide_keys(mask: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """Apply a (B, Tq, Tk) bool `keys` (True = may attend) to a bool (Tq, Tk) or float
    (1, H, Tq, Tk) mask -> (B, Tq, Tk) bool or (B, H, Tq, Tk) float."""
    if mask.dtype == torch.bool:
        return mask[None] & keys
    return mask.masked_fill(~keys[:, None], float("-inf"))


def sequence_masks(n_frames: int, kind: str, window: int, lookahead: int,
                   valid: torch.Tensor | None = None, device=None, slopes: torch.Tensor | None = None):
    """(encoder self, decoder self, decoder cross) masks for a whole sequence of n_frames
    (float masks with the relative bias when `slopes` is given, see the module docstring).

    `valid` (B, T) marks real frames of padded batches: padded keys are hidden from every
    other query (a padded frame still sees itself, so no row is empty)."""
    idx = torch.arange(n_frames, device=device)
    if kind == "streaming":
        enc = band_mask(idx, idx, window - 1, 0, slopes)
        dec = band_mask(idx, idx, window - 1, 0, slopes)
        cross = band_mask(idx, idx, window - 1, lookahead, slopes)
    elif kind == "offline":
        enc = band_mask(idx, idx, None, None, slopes)
        dec = band_mask(idx, idx, None, 0, slopes)
        cross = band_mask(idx, idx, None, None, slopes)
    else:
        raise ValueError(f"unknown mask kind {kind!r}")
    if valid is not None:
        eye = torch.eye(n_frames, dtype=torch.bool, device=device)
        keys = valid[:, None, :] | eye[None]
        enc, dec, cross = hide_keys(enc, keys), hide_keys(dec, keys), hide_keys(cross, keys)
    return enc, dec, cross


# -- eta ------------------------------------------------------------------------------------

def eta_draw_frames(modes, kind: str = "streaming") -> np.ndarray:
    """Bool per frame: draw a new eta here (frame 0, and NS->SS changes when streaming)."""
    modes = np.asarray(modes).astype(np.int64).reshape(-1)
    draw = np.zeros(len(modes), dtype=bool)
    if len(modes):
        draw[0] = True
    if kind == "streaming" and len(modes) > 1:
        draw[1:] = (modes[:-1] == 0) & (modes[1:] != 0)
    return draw


def eta_schedule(model: BodyFormer, modes, seed: int = 0, kind: str = "streaming",
                 variety: float = DEFAULT_VARIETY) -> torch.Tensor:
    """(T, d) eta per frame, drawn exactly as StreamingGenerator draws them."""
    gen = torch.Generator().manual_seed(int(seed))
    draw = eta_draw_frames(modes, kind)
    etas, eta = [], None
    with torch.no_grad():
        for d in draw:
            if d:
                eta = model.sample_prior(gen, scale=variety)[0]
            etas.append(eta)
    if not etas:
        return torch.zeros(0, model.cfg.d_model)
    return torch.stack(etas)


# -- caches ---------------------------------------------------------------------------------

def _keep_last(kv, n_keep: int | None):
    if kv is None or n_keep is None:
        return kv
    k, v = kv
    start = max(0, k.shape[2] - n_keep)
    return k[:, :, start:], v[:, :, start:]


def _cat(kv, new):
    if kv is None:
        return new
    return torch.cat([kv[0], new[0]], dim=2), torch.cat([kv[1], new[1]], dim=2)


class StreamingEncoder:
    """Causal windowed encoder, C frames at a time, state kept here (not in the modules)."""

    def __init__(self, model: BodyFormer, window_frames: int):
        self.model = model
        self.window = int(window_frames)
        self.caches = [None] * len(model.enc_layers)
        self.masks = StepMasks(model.attention_slopes(), next(model.parameters()).device)
        self.n = 0                                   # frames encoded so far
        # the keyword spotter's causal context, cached per layer (KeywordSpotter.step)
        self.spot_state = None
        if model.keyword_spotter is not None:
            self.spot_state = model.keyword_spotter.initial_state(1, next(model.parameters()).device)

    def step(self, speech: torch.Tensor, frames: Frames) -> torch.Tensor:
        """speech (C, 59), frames (1, C) -> encoder states (C, d)."""
        m = self.model
        C = speech.shape[0]
        past = 0 if self.caches[0] is None else self.caches[0][0].shape[2]
        mask = self.masks(self.n, C, self.n - past, past + C, self.window - 1, 0)
        keyword_logits = None
        if self.spot_state is not None:
            keyword_logits, self.spot_state = m.spot_keywords_step(speech[None], self.spot_state)
        x = m.embed_speech(speech[None], frames, keyword_logits)
        for i, layer in enumerate(m.enc_layers):
            x, new_kv = layer(x, mask, past_kv=self.caches[i])
            self.caches[i] = _keep_last(_cat(self.caches[i], new_kv), self.window - 1)
        self.n += C
        return m.enc_norm(x)[0]


class StreamingDecoder:
    """Autoregressive decoder with a KV cache; memory (encoder states) is added as it appears.

    window_frames None with kind "offline": self-attention over all past poses, cross-attention
    over all memory (the caller adds the whole clip's memory first)."""

    def __init__(self, model: BodyFormer, window_frames: int, lookahead_frames: int,
                 kind: str = "streaming"):
        self.model = model
        self.kind = kind
        self.window = int(window_frames)
        self.lookahead = int(lookahead_frames)
        n = len(model.dec_layers)
        self.self_caches = [None] * n
        self.memory = [None] * n
        self.memory_idx = torch.zeros(0, dtype=torch.long)
        self.masks = StepMasks(model.attention_slopes(), next(model.parameters()).device)
        self.n_memory = 0                            # encoder states added so far
        self.n = 0                                   # poses decoded so far

    def add_memory(self, states: torch.Tensor) -> None:
        """Encoder states (C, d) for the next C frames."""
        for i, kv in enumerate(self.model.memory_kv(states[None])):
            self.memory[i] = _cat(self.memory[i], kv)
        new_idx = torch.arange(self.n_memory, self.n_memory + states.shape[0])
        self.memory_idx = torch.cat([self.memory_idx, new_idx])
        self.n_memory += states.shape[0]

    def step(self, prev_pose: torch.Tensor | None, frames: Frames, eta: torch.Tensor) -> torch.Tensor:
        """Decode pose number self.n from the previous pose (None at the start) -> (D,)."""
        m = self.model
        p = self.n
        device = eta.device
        if prev_pose is None:
            prev = torch.zeros(1, 1, m.cfg.pose_dim, device=device)
            is_start = torch.ones(1, 1, dtype=torch.bool, device=device)
        else:
            prev = prev_pose.reshape(1, 1, -1)
            if not m.cfg.feed_previous_pose:          # trained on speech alone: as in training
                prev = torch.zeros_like(prev)
            is_start = torch.zeros(1, 1, dtype=torch.bool, device=device)
        x = m.embed_motion(prev, frames, is_start) + eta.reshape(1, 1, -1)
        first_memory = int(self.memory_idx[0]) if len(self.memory_idx) else self.n_memory
        if self.kind == "streaming":
            cross = self.masks(p, 1, first_memory, len(self.memory_idx), self.window - 1, self.lookahead)
            keep_self = self.window - 1
        else:
            cross = self.masks(p, 1, first_memory, len(self.memory_idx), None, None)
            keep_self = None
        self_mask = None                               # every cached pose is visible ...
        if self.masks.slopes is not None:              # ... with its distance penalty (relative bias)
            n_past = 0 if self.self_caches[0] is None else self.self_caches[0][0].shape[2]
            self_mask = self.masks(p, 1, p - n_past, n_past + 1, None, 0)
        for i, layer in enumerate(m.dec_layers):
            x, new_kv = layer(x, self_mask, self.memory[i], cross, past_kv=self.self_caches[i])
            self.self_caches[i] = _keep_last(_cat(self.self_caches[i], new_kv), keep_self)
        self.n += 1
        if self.kind == "streaming":                   # pose p+1 sees memory j > p+1-W
            # memory_idx counts up by one, so the states to drop are a prefix: a slice, no copy
            drop = int((self.memory_idx <= (p + 1 - self.window)).sum())
            if drop:
                self.memory = [(k[:, :, drop:], v[:, :, drop:]) for k, v in self.memory]
                self.memory_idx = self.memory_idx[drop:]
        return m.pose_out(m.dec_norm(x))[0, 0]


# -- the generator --------------------------------------------------------------------------

class StreamingGenerator:
    """Sans-I/O streaming generation: push speech frames, get poses (frame_index, pose) back.

    frame_index counts from 0 at the first pushed frame; the GPE position is
    start_frame + frame_index. Pose frame t comes out once speech frame t + L is pushed."""

    def __init__(self, model: BodyFormer, lookahead_frames: int = 1, window_frames: int | None = None,
                 seed: int = 0, start_frame: int = 0, variety: float = DEFAULT_VARIETY):
        model.eval()
        self.model = model
        self.lookahead = int(lookahead_frames)
        self.window = int(window_frames or model.cfg.window_frames)
        self.start_frame = int(start_frame)
        self.device = next(model.parameters()).device
        self.encoder = StreamingEncoder(model, self.window)
        self.decoder = StreamingDecoder(model, self.window, self.lookahead, "streaming")
        self.generator = torch.Generator().manual_seed(int(seed))
        self.variety = float(variety)
        self.pending: deque = deque()                # (mode, tprime, eta) of frames not yet decoded
        self.n_in = 0
        self.prev_mode: int | None = None
        self.eta = None
        self.last_pose = None
        self.last_mode_tprime = (0, 0)

    def push(self, speech_t, mode_t: int, tprime_t: int) -> list[tuple[int, np.ndarray]]:
        """One frame: speech (59,) normalised, mode, t'. Returns the poses now ready."""
        return self.push_chunk(np.asarray(speech_t, dtype=np.float32)[None], [mode_t], [tprime_t])

    def push_chunk(self, speech, modes, tprime) -> list[tuple[int, np.ndarray]]:
        """C frames at once (the same numbers as C calls of push): speech (C, 59), modes (C,),
        tprime (C,). A chunk of no frames returns no poses; lengths that disagree are a ValueError."""
        modes = [int(m) for m in np.asarray(modes).reshape(-1)]
        tprime = [int(t) for t in np.asarray(tprime).reshape(-1)]
        shape = np.shape(speech)
        if len(shape) != 2 or shape[0] != len(modes) or len(tprime) != len(modes):
            raise ValueError(f"push_chunk needs speech of shape (C, features) and C modes and C t' "
                             f"values; got speech {tuple(shape)}, {len(modes)} modes, {len(tprime)} t'")
        if not modes:
            return []
        with torch.no_grad():
            for mode, tp in zip(modes, tprime):
                if self.prev_mode is None or (self.prev_mode == 0 and mode != 0):
                    self.eta = self.model.sample_prior(self.generator, scale=self.variety)[0]
                self.prev_mode = mode
                self.pending.append((mode, tp, self.eta))
            self._encode(speech, modes, tprime)
            return self._decode_until(self.n_in - 1 - self.lookahead)

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """End of stream: pad L frames and return the remaining poses."""
        with torch.no_grad():
            if self.lookahead and self.n_in:
                mode, tp = self.last_mode_tprime
                pad = np.zeros((self.lookahead, self.model.cfg.speech_dim), dtype=np.float32)
                self._encode(pad, [mode] * self.lookahead, [tp] * self.lookahead)
            return self._decode_until(self.n_in - 1)

    def _encode(self, speech, modes, tprime) -> None:
        speech = torch.as_tensor(np.asarray(speech, dtype=np.float32), device=self.device)
        frames = Frames.make(torch.tensor(modes), torch.tensor(tprime), self.start_frame + self.n_in)
        frames = Frames(*(f.to(self.device) for f in frames))
        self.decoder.add_memory(self.encoder.step(speech, frames))
        self.n_in += len(modes)
        self.last_mode_tprime = (modes[-1], tprime[-1])

    def _decode_until(self, last: int) -> list[tuple[int, np.ndarray]]:
        out = []
        while self.pending and self.decoder.n <= last:
            p = self.decoder.n
            mode, tp, eta = self.pending.popleft()
            frames = Frames(torch.tensor([[self.start_frame + p]], device=self.device),
                            torch.tensor([[mode]], device=self.device),
                            torch.tensor([[tp]], device=self.device))
            pose = self.decoder.step(self.last_pose, frames, eta)
            self.last_pose = pose
            out.append((p, pose.cpu().numpy().astype(np.float32)))
        return out


def generate(model: BodyFormer, speech, modes, tprime, seed: int = 0, lookahead: int = 1,
             mask: str | None = None, start_frame: int = 0, window_frames: int | None = None,
             variety: float = DEFAULT_VARIETY) -> np.ndarray:
    """Whole-clip generation: one masked encoder pass, then cached autoregressive decoding.

    speech (T, 59) normalised, modes (T,), tprime (T,) -> poses (T, D) normalised. With the
    streaming mask this gives the same poses as StreamingGenerator (same seed, L, W, start)."""
    kind = mask or model.cfg.mask
    window = int(window_frames or model.cfg.window_frames)
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    speech = np.asarray(speech, dtype=np.float32)
    modes = np.asarray(modes, dtype=np.int64).reshape(-1)
    tprime = np.asarray(tprime, dtype=np.int64).reshape(-1)
    T = len(modes)
    if T == 0:
        return np.zeros((0, model.cfg.pose_dim), dtype=np.float32)
    pad = lookahead if kind == "streaming" else 0
    sp = np.concatenate([speech, np.zeros((pad, speech.shape[1]), np.float32)])
    md = np.concatenate([modes, np.full(pad, modes[-1])])
    tp = np.concatenate([tprime, np.full(pad, tprime[-1])])
    try:
        with torch.no_grad():
            frames = Frames.make(torch.tensor(md, device=device), torch.tensor(tp, device=device),
                                 start_frame)
            enc_mask, _, _ = sequence_masks(len(md), kind, window, lookahead, device=device,
                                            slopes=model.attention_slopes())
            memory = model.encode(torch.tensor(sp, device=device)[None], frames, enc_mask)[0]
            etas = eta_schedule(model, modes, seed, kind, variety).to(device)
            dec = StreamingDecoder(model, window, lookahead, kind)
            dec.add_memory(memory)
            out, prev = [], None
            for p in range(T):
                prev = dec.step(prev, frames.slice(p, p + 1), etas[p])
                out.append(prev)
            return torch.stack(out).cpu().numpy().astype(np.float32)
    finally:
        model.train(was_training)
