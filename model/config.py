"""Model configuration: one dataclass, two named configs (`paper`, `live`).

A config is plain data (ints, floats, bools, strings), so it travels inside a
checkpoint as a dict (`to_dict` / `from_dict`) and rebuilds the same network.

Frames are at 20 fps (docs/ARCHITECTURE.md). Sizes:
    speech_dim = mel_dim (27 log-mel) + word_dim (32 PCA word features) = 59
    pose_dim   = root_dim (3, metres) + 6 * J (6D rotations); Bandai J = 21 -> 129

Named configs
    paper  d_model 512, 8 heads as published (§3.2). The paper does not state the depth
           or the feed-forward width; we read "similar to the vanilla transformer" as
           6 encoder + 6 decoder layers with d_ff 2048. Built and stepped in a test,
           not trained here (Decision 18).
    live   d_model 128, 4 heads, 3 + 3 layers, d_ff 256: one cached decoder step with a
           full 200-frame window costs a few milliseconds on one CPU thread (measured
           by `bodyformer bench`; see docs/RESULTS.md).

Ablations (paper §4.4): use_mpe=False (GPE only, "w/o M"), use_words=False ("w/o Word"),
use_audio=False ("w/o Audio"); "w/o P" (no pre-training) is a training flag
(`bodyformer train --stage crossmodal` alone).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from bodyformer.model.errors import UserError

MASKS = ("streaming", "offline")


@dataclass
class ModelConfig:
    # input / output sizes
    speech_dim: int = 59
    mel_dim: int = 27
    pose_dim: int = 129
    root_dim: int = 3
    n_modes: int = 3                 # NS, SS, LS
    # transformer
    d_model: int = 128
    n_heads: int = 4
    n_enc_layers: int = 3
    n_dec_layers: int = 3
    d_ff: int = 256
    dropout: float = 0.1
    # the set-transformer posterior (two MABs + a PMA with one seed, §3.2)
    n_set_heads: int = 4
    # streaming (Decision 2, 3)
    window_frames: int = 200         # W: a frame sees itself and W-1 past frames
    max_lookahead_frames: int = 20   # training draws L in 0..max_lookahead_frames
    max_start_offset: int = 2 ** 20  # GPE start offset drawn in [0, this) in training
    mask: str = "streaming"          # "streaming" | "offline" (the paper's whole-clip model)
    # False: the decoder's previous-pose input is always the zero (mean) pose, in training and at
    # inference alike, so the motion comes from speech and eta alone (`train --motion-dropout 1`)
    feed_previous_pose: bool = True
    # True: every attention layer of the encoder and decoder subtracts slope_h * |i - j| (frames)
    # from head h's scores (Press et al. 2022, "ALiBi"; bodyformer.relative_slopes), so attention
    # prefers nearby frames: the sinusoids alone left the trained attention uniform over the clip
    # (docs/RESULTS.md, "Attention that could not find a word"). `train --relative-bias`.
    relative_bias: bool = False
    # False: no GPE added to the embeddings; positions come from the relative bias (and MPE's t').
    # With start offsets drawn in [0, 2^20) every GPE frequency has a random phase per sequence, so
    # GPE added a full-rank vector of norm 8 (against the LayerNorm output's 11) that the network
    # saw as noise at every token (docs/RESULTS.md, "Attention that could not find a word").
    # `train --no-gpe`.
    use_gpe: bool = True
    # > 0: a keyword spotter (model/keyword_spotter.py) names, per frame and from the mel alone,
    # which of this many lexicon gesture classes is being spoken (0: none); its probabilities join the
    # speech embedding. Recognised words reach the model 0.45-1.05 s after they end, after the
    # gesture's window at the live 50 ms lookahead, so only a word's sound can carry its class in time
    # (docs/RESULTS.md, "A keyword spotter"). Trained by `train --keyword-weight`.
    n_keyword_classes: int = 0
    # ablations
    use_mpe: bool = True
    use_words: bool = True
    use_audio: bool = True

    def __post_init__(self) -> None:
        self.validate()

    @property
    def word_dim(self) -> int:
        return self.speech_dim - self.mel_dim

    def validate(self) -> None:
        problems = []
        if self.d_model % 2:
            problems.append("d_model must be even (sin/cos pairs)")
        if self.d_model % self.n_heads or self.d_model % self.n_set_heads:
            problems.append("d_model must be divisible by n_heads and n_set_heads")
        if not self.use_gpe and not self.relative_bias:
            problems.append("use_gpe False needs relative_bias True (else nothing tells positions apart)")
        if self.mask not in MASKS:
            problems.append(f"mask must be one of {MASKS}, not {self.mask!r}")
        if not 0 <= self.mel_dim <= self.speech_dim:
            problems.append("mel_dim must lie in 0..speech_dim")
        if (self.pose_dim - self.root_dim) % 6 or self.pose_dim <= self.root_dim:
            problems.append("pose_dim must be root_dim + 6 * joints")
        if self.window_frames < 1 or self.max_lookahead_frames < 0:
            problems.append("window_frames must be >= 1 and max_lookahead_frames >= 0")
        if min(self.n_enc_layers, self.n_dec_layers, self.d_ff, self.speech_dim) < 1:
            problems.append("layer counts, d_ff and speech_dim must be positive")
        if self.n_keyword_classes < 0:
            problems.append("n_keyword_classes must be >= 0")
        if not 0.0 <= self.dropout < 1.0:
            problems.append("dropout must lie in [0, 1)")
        if problems:
            raise UserError(f"invalid model config: {'; '.join(problems)}.")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        if not isinstance(d, dict):
            raise UserError("a model config must be a JSON object / dict.")
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise UserError(f"unknown model config keys: {', '.join(unknown)}.")
        kwargs = {}
        for name, value in d.items():
            want = type(getattr(cls(), name))
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, want) or (want is int and isinstance(value, bool)):
                raise UserError(f"model config key {name!r} must be {want.__name__}, "
                                f"not {type(value).__name__}.")
            kwargs[name] = value
        return cls(**kwargs)

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)


CONFIGS: dict[str, dict] = {
    "paper": dict(d_model=512, n_heads=8, n_set_heads=8, n_enc_layers=6, n_dec_layers=6,
                  d_ff=2048, dropout=0.1),
    "live": dict(d_model=128, n_heads=4, n_set_heads=4, n_enc_layers=3, n_dec_layers=3,
                 d_ff=256, dropout=0.1),
}


def get_config(name_or_path: str, **overrides) -> ModelConfig:
    """A named config (`paper`, `live`) or a JSON file of ModelConfig fields."""
    if name_or_path in CONFIGS:
        return ModelConfig(**{**CONFIGS[name_or_path], **overrides})
    path = Path(name_or_path)
    if not path.is_file():
        raise UserError(f"config {name_or_path!r} is neither one of {sorted(CONFIGS)} nor a JSON file.")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: cannot read the model config as JSON ({exc}).") from None
    cfg = ModelConfig.from_dict(data)
    return cfg.replace(**overrides) if overrides else cfg
