"""The BodyFormer network (paper §3.2), written so that streaming with caches is easy.

Five sub-networks:
  1. projection nets: speech (59) and motion (pose_dim) -> d_model, each 2 FC layers with GELU;
     a linear projection layer d_model -> pose_dim (and, for masked speech modelling, -> 59);
  2. embedding layer: Embed(x, t, t', m) = LayerNorm(c*x + MPE(m, t')) + GPE(t), c = sqrt(d_model/3);
     GPE and MPE are learnable sinusoids [sin(w t), cos(w t)] with d_model/2 learnable frequencies
     initialised as Vaswani et al. (Decision 4): one frequency vector for GPE, one per mode for MPE,
     shared by the speech and the motion embedding (each has its own LayerNorm);
  3. transformer encoder (speech) and decoder (previous poses, cross-attention to the encoder);
  4. sequence-embedding set transformer (two MABs, a PMA with one seed) -> posterior q(eta);
  5. sampling layer: a learnable diagonal Gaussian prior p(eta); eta (d_model) is added to the
     decoder's embedded previous motions.
Ours, optional (config.n_keyword_classes > 0): a keyword spotter (model/keyword_spotter.py) whose
class probabilities, through a linear layer, are added to the projected speech before the embedding.

Conventions
  - Tensors are batch-first: speech (B, T, 59), pose (B, T, D), frame info (B, T).
  - `Frames(t, mode, tprime)`: t is the absolute frame index from the stream's start
    (int64; the GPE phase is computed in float64, Decision 3), mode in {0 NS, 1 SS, 2 LS},
    tprime = frames since the mode label began.
  - Decoder position t takes the previous pose y_{t-1} (shifted by one) and predicts y_t;
    where there is no previous pose (`is_start`), a learned start vector stands in for the
    projected pose. Position t embeds with frame t's (t, mode, t').
  - Masks are boolean, True = may attend, shape (Tq, Tk) or (B, Tq, Tk); with
    `cfg.relative_bias` they are float instead, (1 or B, heads, Tq, Tk): 0 - slope_h * |i - j|
    where allowed, -inf elsewhere (`relative_slopes`). Both are built in `streaming.py`.
    Every layer exposes its keys/values so that `streaming.py` can cache them.
  - Transformer layers are pre-LayerNorm (with a final LayerNorm), a stable form of the
    vanilla transformer for small data; the set transformer's MAB is eq. 4-5 as written (post-LN).
  - Ablations zero the input dims they remove (audio = dims [0, mel_dim), words = the rest),
    in training and at inference alike.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from bodyformer.model.config import ModelConfig
from bodyformer.model.keyword_spotter import KeywordSpotter

SINUSOID_BASE = 10000.0
LOGVAR_RANGE = (-12.0, 8.0)


def relative_slopes(n_heads: int) -> torch.Tensor:
    """(n_heads,) ALiBi slopes per frame of distance: 2^(-8 (h+1) / n_heads). With 4 heads:
    1/4, 1/16, 1/64, 1/256, i.e. heads that look about 0.2 s, 0.8 s, 3 s and 13 s around a frame."""
    h = torch.arange(1, n_heads + 1, dtype=torch.float32)
    return torch.pow(2.0, -8.0 * h / n_heads)


class Frames(NamedTuple):
    """Per-frame side information: absolute index t, mode m, frames in mode t'. Each (B, T)."""
    t: torch.Tensor
    mode: torch.Tensor
    tprime: torch.Tensor

    def slice(self, start: int, stop: int) -> "Frames":
        return Frames(self.t[:, start:stop], self.mode[:, start:stop], self.tprime[:, start:stop])

    @staticmethod
    def make(modes, tprime, t0=0) -> "Frames":
        """Frames of sequences starting at absolute frame t0 (an int or a (B,) tensor)."""
        modes = torch.as_tensor(modes, dtype=torch.long)
        tprime = torch.as_tensor(tprime, dtype=torch.long, device=modes.device)
        if modes.dim() == 1:
            modes, tprime = modes[None], tprime[None]
        B, T = modes.shape
        t0 = torch.as_tensor(t0, dtype=torch.long, device=modes.device).reshape(-1, 1)
        t = t0 + torch.arange(T, device=modes.device)[None]
        return Frames(t.expand(B, T), modes, tprime)


class LearnableSinusoid(nn.Module):
    """[sin(w t), cos(w t)] with learnable w (n_sets vectors of d_model/2 frequencies)."""

    def __init__(self, d_model: int, n_sets: int = 1):
        super().__init__()
        i = torch.arange(d_model // 2, dtype=torch.float64)
        omega = SINUSOID_BASE ** (-2.0 * i / d_model)
        self.omega = nn.Parameter(omega.float().repeat(n_sets, 1))

    def forward(self, t: torch.Tensor, which: torch.Tensor | None = None,
                origin: torch.Tensor | None = None) -> torch.Tensor:
        """t (...,) -> (..., d). With `origin` (broadcastable to t, e.g. each sequence's first
        frame), the value is the same but the frequencies' gradient comes only from t - origin:
        with start offsets up to 2^20 the gradient through w * origin is a common phase shift
        that the model must ignore anyway (offsets are random), and would swamp the signal."""
        w = (self.omega[0] if which is None else self.omega[which]).to(torch.float64)
        t = t.to(torch.float64).unsqueeze(-1)
        if origin is None:
            phase = t * w                                                    # float64 phase
        else:
            o = origin.to(torch.float64).unsqueeze(-1)
            phase = (t - o) * w + o * w.detach()
        return torch.cat([torch.sin(phase), torch.cos(phase)], dim=-1).to(torch.float32)


class ProjectionNet(nn.Module):
    """2 fully connected layers with GELU (§3.2)."""

    def __init__(self, d_in: int, d_model: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_model)
        self.fc2 = nn.Linear(d_model, d_model)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class FeedForward(nn.Module):
    def __init__(self, d_model: int, d_ff: int, dropout: float):
        super().__init__()
        self.fc1 = nn.Linear(d_model, d_ff)
        self.fc2 = nn.Linear(d_ff, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):
        return self.fc2(self.drop(F.gelu(self.fc1(x))))


class Attention(nn.Module):
    """Multi-head attention whose keys/values can be computed (and cached) separately."""

    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def _split(self, x):                      # (B, n, d) -> (B, h, n, d/h)
        B, n, d = x.shape
        return x.view(B, n, self.n_heads, d // self.n_heads).transpose(1, 2)

    def keys_values(self, x):
        k, v = self.kv(x).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def forward(self, x_q, k, v, mask=None):
        q = self._split(self.q(x_q))
        if mask is not None and mask.dim() == 3:
            mask = mask[:, None]                  # boolean (B, Tq, Tk): broadcast over heads
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        B, h, n, dh = y.shape
        return self.out(y.transpose(1, 2).reshape(B, n, h * dh))


def _with_past(kv, past):
    if past is None:
        return kv
    return torch.cat([past[0], kv[0]], dim=2), torch.cat([past[1], kv[1]], dim=2)


class EncoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.attn = Attention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.ff = FeedForward(cfg.d_model, cfg.d_ff, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x, mask, past_kv=None):
        """x: the new frames; past_kv: cached (k, v) of earlier frames. Returns (x, new (k, v))."""
        h = self.ln1(x)
        new_kv = self.attn.keys_values(h)
        k, v = _with_past(new_kv, past_kv)
        x = x + self.drop(self.attn(h, k, v, mask))
        x = x + self.drop(self.ff(self.ln2(x)))
        return x, new_kv


class DecoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.self_attn = Attention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.cross_attn = Attention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.ln3 = nn.LayerNorm(cfg.d_model)
        self.ff = FeedForward(cfg.d_model, cfg.d_ff, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x, self_mask, memory_kv=None, cross_mask=None, past_kv=None):
        """memory_kv None bypasses cross-attention (masked motion modelling, §3.4)."""
        h = self.ln1(x)
        new_kv = self.self_attn.keys_values(h)
        k, v = _with_past(new_kv, past_kv)
        x = x + self.drop(self.self_attn(h, k, v, self_mask))
        if memory_kv is not None:
            x = x + self.drop(self.cross_attn(self.ln2(x), memory_kv[0], memory_kv[1], cross_mask))
        x = x + self.drop(self.ff(self.ln3(x)))
        return x, new_kv


class MAB(nn.Module):
    """Set-transformer block: MAB(Q, K) = LN(H + FF(H)), H = LN(Q + Multihead(Q, K, K)) (eq. 4-5)."""

    def __init__(self, d_model: int, n_heads: int, d_ff: int, dropout: float):
        super().__init__()
        self.attn = Attention(d_model, n_heads, dropout)
        self.ln1 = nn.LayerNorm(d_model)
        self.ff = FeedForward(d_model, d_ff, dropout)
        self.ln2 = nn.LayerNorm(d_model)

    def forward(self, q, kv, mask=None):
        k, v = self.attn.keys_values(kv)
        h = self.ln1(q + self.attn(q, k, v, mask))
        return self.ln2(h + self.ff(h))


class SetPosterior(nn.Module):
    """phi(y): two MABs (self-attention over the frames) and PMA_1 -> (mu, logvar) of q(eta)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.mab1 = MAB(d, cfg.n_set_heads, cfg.d_ff, cfg.dropout)
        self.mab2 = MAB(d, cfg.n_set_heads, cfg.d_ff, cfg.dropout)
        self.pool_ff = FeedForward(d, cfg.d_ff, cfg.dropout)
        self.seed = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.pma = MAB(d, cfg.n_set_heads, cfg.d_ff, cfg.dropout)
        self.head = nn.Linear(d, 2 * d)

    def forward(self, x, valid=None):
        mask = None if valid is None else valid[:, None, :]          # (B, 1, T): keys only
        h = self.mab1(x, x, mask)
        h = self.mab2(h, h, mask)
        s = self.pma(self.seed.expand(x.shape[0], 1, -1), self.pool_ff(h), mask)[:, 0]
        mu, logvar = self.head(s).chunk(2, dim=-1)
        return mu, logvar.clamp(*LOGVAR_RANGE)


class BodyFormer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.emb_scale = math.sqrt(d / 3.0)
        self.speech_in = ProjectionNet(cfg.speech_dim, d)
        self.motion_in = ProjectionNet(cfg.pose_dim, d)
        self.start = nn.Parameter(torch.zeros(d))
        self.gpe = LearnableSinusoid(d, 1)
        self.mpe = LearnableSinusoid(d, cfg.n_modes) if cfg.use_mpe else None
        self.speech_norm = nn.LayerNorm(d)
        self.motion_norm = nn.LayerNorm(d)
        self.enc_layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_enc_layers))
        self.enc_norm = nn.LayerNorm(d)
        self.dec_layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.n_dec_layers))
        self.dec_norm = nn.LayerNorm(d)
        self.pose_out = nn.Linear(d, cfg.pose_dim)
        self.speech_out = nn.Linear(d, cfg.speech_dim)        # masked speech modelling head
        # the lexicon gesture class being spoken, from the mel alone (model/keyword_spotter.py), and
        # its probabilities' way into the speech embedding (zero at first: a fine-tune starts unchanged)
        self.keyword_spotter = self.keyword_in = None
        if cfg.n_keyword_classes:
            self.add_keyword_spotter(cfg.n_keyword_classes)
        self.posterior = SetPosterior(cfg)
        self.prior_mu = nn.Parameter(torch.zeros(d))
        self.prior_logvar = nn.Parameter(torch.zeros(d))
        feature_mask = torch.ones(cfg.speech_dim)
        if not cfg.use_audio:
            feature_mask[: cfg.mel_dim] = 0
        if not cfg.use_words:
            feature_mask[cfg.mel_dim:] = 0
        self.register_buffer("feature_mask", feature_mask, persistent=False)

    # -- embedding -------------------------------------------------------------------------
    def _embed(self, norm, x, frames: Frames):
        h = self.emb_scale * x
        if self.mpe is not None:
            h = h + self.mpe(frames.tprime, frames.mode)
        if not self.cfg.use_gpe:                  # positions by distance only (relative_bias)
            return norm(h)
        origin = frames.t[:, :1] if self.training else None
        return norm(h) + self.gpe(frames.t, origin=origin)

    def set_dropout(self, p: float) -> None:
        """Every dropout of the network (its layers' and its attention's) to p, and cfg.dropout with
        them (`train --dropout`: a fine-tune with another rate than its checkpoint's)."""
        for module in self.modules():
            if isinstance(module, nn.Dropout):
                module.p = p
            elif isinstance(module, Attention):
                module.dropout = p
        self.cfg = self.cfg.replace(dropout=p)

    def add_keyword_spotter(self, n_classes: int) -> None:
        """Give this network a keyword spotter for n_classes lexicon classes (fresh weights; the way in
        starts at zero, so the network computes what it did before until training moves it)."""
        self.keyword_spotter = KeywordSpotter(self.cfg.mel_dim, n_classes)
        self.keyword_in = nn.Linear(n_classes + 1, self.cfg.d_model)
        nn.init.zeros_(self.keyword_in.weight)
        nn.init.zeros_(self.keyword_in.bias)

    def _spotter_mel(self, speech):
        return (speech * self.feature_mask)[..., : self.cfg.mel_dim]

    def spot_keywords(self, speech):
        """Normalised speech (B, T, 59) -> keyword logits (B, T, 1 + K) from its mel columns."""
        return self.keyword_spotter(self._spotter_mel(speech))

    def spot_keywords_step(self, speech, state):
        """A stream's next frames (B, C, 59) and the spotter's state (KeywordSpotter.initial_state)
        -> (logits (B, C, 1 + K), the next state)."""
        return self.keyword_spotter.step(self._spotter_mel(speech), state)

    def embed_speech(self, speech, frames: Frames, keyword_logits=None):
        """With a keyword spotter, its class probabilities are added to the projected speech;
        `keyword_logits` (B, T, 1 + K) are used when given (a stream computes them with the past)."""
        x = self.speech_in(speech * self.feature_mask)
        if self.keyword_spotter is not None:
            logits = self.spot_keywords(speech) if keyword_logits is None else keyword_logits
            x = x + self.keyword_in(torch.softmax(logits, dim=-1))
        return self._embed(self.speech_norm, x, frames)

    def embed_motion(self, pose, frames: Frames, is_start=None):
        x = self.motion_in(pose)
        if is_start is not None:
            x = torch.where(is_start[..., None], self.start.expand_as(x), x)
        return self._embed(self.motion_norm, x, frames)

    # -- encoder / decoder -----------------------------------------------------------------
    def encode(self, speech, frames: Frames, mask, keyword_logits=None):
        """Speech (B, T, 59) -> encoder states (B, T, d)."""
        x = self.embed_speech(speech, frames, keyword_logits)
        for layer in self.enc_layers:
            x, _ = layer(x, mask)
        return self.enc_norm(x)

    def memory_kv(self, memory):
        """Cross-attention keys/values of encoder states, one (k, v) per decoder layer."""
        return [layer.cross_attn.keys_values(memory) for layer in self.dec_layers]

    def decode(self, prev_pose, frames: Frames, memory, self_mask, cross_mask=None,
               eta=None, is_start=None):
        """Previous poses (B, T, D) -> predicted poses (B, T, D). memory None: no cross-attention."""
        x = self.embed_motion(prev_pose, frames, is_start)
        if eta is not None:
            x = x + (eta[:, None] if eta.dim() == 2 else eta)
        mkv = self.memory_kv(memory) if memory is not None else [None] * len(self.dec_layers)
        for layer, kv in zip(self.dec_layers, mkv):
            x, _ = layer(x, self_mask, kv, cross_mask)
        return self.pose_out(self.dec_norm(x))

    # -- variational part ------------------------------------------------------------------
    def posterior_params(self, pose, frames: Frames, valid=None):
        """q(eta | phi(y)) from the target motion sequence: (mu, logvar), each (B, d)."""
        return self.posterior(self.embed_motion(pose, frames), valid)

    def attention_slopes(self) -> torch.Tensor | None:
        """The relative-bias slopes of this network's attention heads (None without the bias)."""
        return relative_slopes(self.cfg.n_heads) if self.cfg.relative_bias else None

    def prior_params(self):
        return self.prior_mu, self.prior_logvar.clamp(*LOGVAR_RANGE)

    def sample_prior(self, generator: torch.Generator | None = None, n: int = 1, scale: float = 1.0):
        """n draws of eta ~ p(eta), (n, d). The noise is drawn on the CPU so seeds agree everywhere.
        scale multiplies the prior's standard deviation (1: the prior; 0: its mean, every seed alike);
        the same generator state gives the same direction at every scale."""
        mu, logvar = self.prior_params()
        noise = torch.randn(n, self.cfg.d_model, generator=generator).to(mu.device)
        return mu + float(scale) * torch.exp(0.5 * logvar) * noise

    # -- the training passes ---------------------------------------------------------------
    def forward(self, speech, frames: Frames, prev_pose, enc_mask, self_mask, cross_mask,
                target_pose=None, is_start=None, valid=None, eta=None, keyword_logits=None):
        """Cross-modal pass. With target_pose, eta is sampled from the posterior
        (reparameterised); else eta (B, d) or (B, T, d) is used, or drawn from the prior.
        keyword_logits: the spotter's output when computed from other speech than the encoder reads
        (`train --audio-dropout`); by default the spotter hears `speech`."""
        if keyword_logits is None and self.keyword_spotter is not None:
            keyword_logits = self.spot_keywords(speech)
        memory = self.encode(speech, frames, enc_mask, keyword_logits)
        mu_q = logvar_q = None
        if eta is None and target_pose is not None:
            mu_q, logvar_q = self.posterior_params(target_pose, frames, valid)
            eta = mu_q + torch.exp(0.5 * logvar_q) * torch.randn_like(mu_q)
        elif eta is None:
            eta = self.sample_prior(n=speech.shape[0])
        pose = self.decode(prev_pose, frames, memory, self_mask, cross_mask, eta, is_start)
        return {"pose": pose, "mu_q": mu_q, "logvar_q": logvar_q, "eta": eta,
                "keyword_logits": keyword_logits}

    def reconstruct_speech(self, speech, frames: Frames, mask):
        """Masked speech modelling: encoder alone + speech head -> (B, T, 59)."""
        return self.speech_out(self.encode(speech, frames, mask))

    def reconstruct_motion(self, prev_pose, frames: Frames, self_mask, is_start=None):
        """Masked motion modelling: decoder alone, cross-attention bypassed -> (B, T, D)."""
        return self.decode(prev_pose, frames, None, self_mask, None, None, is_start)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
