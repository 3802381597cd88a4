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
    in a stream alike, so `StreamingEncoder` reproduces a whole-sequence pass by keeping the last
    RECEPTIVE_FIELD - 1 frames and passing them as `past`.
  - Layers: a 1x1 input projection, then residual blocks relu(LayerNorm(dilated conv)), kernel
    KERNEL, dilations DILATIONS, each "valid" (no padding inside): the input is padded once with
    RECEPTIVE_FIELD - 1 zero frames, and each block's output is its last frames. LayerNorm is over
    channels per frame (nothing from other frames).
"""
from __future__ import annotations

import torch
from torch import nn

KERNEL = 3
DILATIONS = (1, 2, 4, 8, 1, 2)
HIDDEN = 96
RECEPTIVE_FIELD = 1 + (KERNEL - 1) * sum(DILATIONS)     # 37 frames, 1.85 s


class _Block(nn.Module):
    def __init__(self, channels: int, dilation: int):
        super().__init__()
        self.pad = (KERNEL - 1) * dilation
        self.conv = nn.Conv1d(channels, channels, KERNEL, dilation=dilation)
        self.norm = nn.LayerNorm(channels)

    def forward(self, h):                                   # (B, C, T) -> (B, C, T - pad)
        y = self.conv(h)                                    # "valid": output frame i reads i..i+pad
        return h[..., self.pad:] + torch.relu(self.norm(y.transpose(1, 2)).transpose(1, 2))


class KeywordSpotter(nn.Module):
    def __init__(self, mel_dim: int, n_classes: int):
        super().__init__()
        self.inp = nn.Conv1d(mel_dim, HIDDEN, 1)
        self.blocks = nn.ModuleList(_Block(HIDDEN, d) for d in DILATIONS)
        self.out = nn.Conv1d(HIDDEN, n_classes + 1, 1)

    def forward(self, mel, past=None):
        """(B, T, mel_dim) normalised log-mel -> (B, T, 1 + n_classes) logits. `past` (B,
        RECEPTIVE_FIELD - 1, mel_dim): the mel frames before these (a stream's); None: zeros."""
        if past is None:
            mel = nn.functional.pad(mel, (0, 0, RECEPTIVE_FIELD - 1, 0))  # the zero past
        else:
            mel = torch.cat([past, mel], dim=1)
        h = self.inp(mel.transpose(1, 2))
        for block in self.blocks:
            h = block(h)
        return self.out(h).transpose(1, 2)
