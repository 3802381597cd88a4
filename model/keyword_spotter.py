"""The keyword spotter: from the sound alone, which lexicon gesture class is being spoken, per frame.

Why it exists: recognised words reach the model 0.45-1.05 s after they end (docs/RESULTS.md, "ASR on
Piper speech"), after the window where a word's gesture belongs at the live 50 ms lookahead, and the
motion loss alone never taught the encoder to hear a lexicon word (semantics with and without words
were equal). A small causal network on the log-mel learns it from `prepare`'s per-frame labels
(clip{i}_keyword) and hands its class probabilities to the speech embedding (BodyFormer.embed_speech).

Conventions
  - Input: the model's normalised log-mel, (B, T, mel_dim), 20 fps. Output: logits (B, T, 1 + K):
    class 0 = no lexicon word, 1..K = the cache's ``keyword_classes`` in order.
  - Causal: frame t's logits depend on mel frames t - RECEPTIVE_FIELD + 1 ... t only; frames before
    the start of a sequence count as zeros (the normalised mean, silence-like), in training crops and
    in a stream alike. A stream (`StreamingEncoder`) runs `step` on each new frame with a state of
    each block's last `pad` input frames (`initial_state`: the layers' response to the zero past), so
    a frame costs one output per layer instead of a pass over the whole receptive field, and the
    stream equals the whole-sequence pass.
  - Layers: a 1x1 input projection, then residual blocks relu(LayerNorm(dilated conv)), kernel
    KERNEL, dilations DILATIONS, each "valid" (no padding inside): each block reads its state (its
    last `pad` input frames) followed by the new frames, and its output is as long as the new
    frames. LayerNorm is over channels per frame (nothing from other frames).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

KERNEL = 3
NONE_LOGIT_GAP = 1e4        # `delay_logits`' fill: "no lexicon word" this many logits above every class
DILATIONS = (1, 2, 4, 8, 1, 2)
HIDDEN = 96
RECEPTIVE_FIELD = 1 + (KERNEL - 1) * sum(DILATIONS)     # 37 frames, 1.85 s


class _Block(nn.Module):
    def __init__(self, channels: int, dilation: int):
        super().__init__()
        self.dilation = dilation
        self.pad = (KERNEL - 1) * dilation
        self.conv = nn.Conv1d(channels, channels, KERNEL, dilation=dilation)
        self.norm = nn.LayerNorm(channels)

    def forward(self, h):                                   # (B, C, T) -> (B, C, T - pad)
        if h.shape[-1] == self.pad + 1:
            # one output frame (a stream's step): the same sum as one matrix product over its
            # KERNEL taps; conv1d's call costs about six times as much at this size
            taps = h[..., ::self.dilation].flatten(1)       # (B, C * KERNEL), tap-minor like the weight
            y = F.linear(taps, self.conv.weight.flatten(1), self.conv.bias)[..., None]
        else:
            y = self.conv(h)                                # "valid": output frame i reads i..i+pad
        return h[..., self.pad:] + torch.relu(self.norm(y.transpose(1, 2)).transpose(1, 2))


class KeywordSpotter(nn.Module):
    def __init__(self, mel_dim: int, n_classes: int):
        super().__init__()
        self.inp = nn.Conv1d(mel_dim, HIDDEN, 1)
        self.blocks = nn.ModuleList(_Block(HIDDEN, d) for d in DILATIONS)
        self.out = nn.Conv1d(HIDDEN, n_classes + 1, 1)

    def forward(self, mel):
        """(B, T, mel_dim) normalised log-mel -> (B, T, 1 + n_classes) logits; zeros before frame 0."""
        logits, _ = self.step(mel, self.initial_state(mel.shape[0], mel.device))
        return logits

    def initial_state(self, batch: int = 1, device=None) -> list:
        """Before the first frame: per block, its last `pad` input frames (B, HIDDEN, pad) as the zero
        past gives them."""
        h = self.inp(torch.zeros(batch, self.inp.in_channels, RECEPTIVE_FIELD - 1, device=device))
        state = []
        for i, block in enumerate(self.blocks):
            state.append(h[..., h.shape[-1] - block.pad:])
            if i + 1 < len(self.blocks):           # the last block's input is exactly its state
                h = block(h)
        return state

    def step(self, mel, state: list):
        """(B, C, mel_dim) the next C frames, the state before them -> (logits (B, C, 1 + n_classes),
        the state after them)."""
        h = self.inp(mel.transpose(1, 2))
        after = []
        for block, before in zip(self.blocks, state):
            h = torch.cat([before, h], dim=-1)
            after.append(h[..., h.shape[-1] - block.pad:])
            h = block(h)
        return self.out(h).transpose(1, 2), after


def delay_logits(logits, lags):
    """Each sequence's spotter output heard later, as the decoder meets it live (`train --spotter-lag`).

    logits (B, T, 1 + K), lags (B,) whole frames >= 0 -> (B, T, 1 + K) where sequence b's frame t holds
    its frame t - lags[b], and its first lags[b] frames say "no lexicon word" (class 0, by
    NONE_LOGIT_GAP). Why: on its training clips the spotter names a word's class at its onset 65 % of
    the time and 0.1 s later 92 %; on unseen voices and sentences 35 % and 53 % (docs/RESULTS.md),
    so a decoder trained on the former meets a later, weaker signal live than any it learned from.
    """
    B, T, C = logits.shape
    t = torch.arange(T, device=logits.device)[None, :] - lags.to(logits.device)[:, None]     # (B, T)
    shifted = torch.gather(logits, 1, t.clamp_min(0)[..., None].expand(B, T, C))
    none = torch.full_like(logits, -NONE_LOGIT_GAP)
    none[..., 0] = 0.0
    return torch.where((t >= 0)[..., None], shifted, none)
