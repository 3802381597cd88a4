"""The network of paper §3.2 and its configs: shapes, the embedding formula, the variational part,
ablations, the pre-training paths, and a training step of the published size."""
import json
import math

import pytest
import torch

from bodyformer.model import losses
from bodyformer.model.bodyformer import BodyFormer, Frames, count_parameters
from bodyformer.model.config import ModelConfig, get_config
from bodyformer.model.errors import UserError
from bodyformer.model.streaming import sequence_masks

torch.set_num_threads(1)


def small(**kw):
    return get_config("live", d_model=32, n_heads=4, n_set_heads=4, n_enc_layers=1, n_dec_layers=1,
                      d_ff=64, pose_dim=15, window_frames=8, **kw)


def batch(B=2, T=12, pose_dim=15, seed=0):
    g = torch.Generator().manual_seed(seed)
    speech = torch.randn(B, T, 59, generator=g)
    pose = torch.randn(B, T, pose_dim, generator=g)
    modes = torch.randint(0, 3, (B, T), generator=g)
    tprime = torch.randint(0, 200, (B, T), generator=g)
    return speech, pose, Frames.make(modes, tprime, torch.tensor([0, 123456])[:B])


def test_named_configs_and_round_trip(tmp_path):
    paper, live = get_config("paper"), get_config("live")
    assert (paper.d_model, paper.n_heads, paper.speech_dim, paper.pose_dim) == (512, 8, 59, 129)
    assert (live.window_frames, live.max_lookahead_frames, live.mask) == (200, 20, "streaming")
    assert ModelConfig.from_dict(live.to_dict()) == live
    assert json.loads(json.dumps(paper.to_dict())) == paper.to_dict()
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"d_model": 64, "n_heads": 2, "n_set_heads": 2}))
    assert get_config(str(p)).d_model == 64
    with pytest.raises(UserError):
        get_config("nosuch")
    with pytest.raises(UserError):
        ModelConfig.from_dict({"d_model": "big"})
    with pytest.raises(UserError):
        ModelConfig.from_dict({"colour": 1})
    with pytest.raises(UserError):
        ModelConfig(d_model=30, n_heads=4)
    with pytest.raises(UserError):
        ModelConfig(mask="sideways")


def test_embedding_is_layernorm_of_scaled_input_plus_mpe_plus_gpe():
    m = BodyFormer(small()).eval()
    speech, _, frames = batch()
    x = m.speech_in(speech)
    c = math.sqrt(32 / 3)
    # MPE: one frequency vector per mode, over t'; GPE: one vector, over the absolute t
    w_m = m.mpe.omega[frames.mode]
    mpe = torch.cat([torch.sin(frames.tprime[..., None] * w_m.double()),
                     torch.cos(frames.tprime[..., None] * w_m.double())], -1).float()
    w = m.gpe.omega[0].double()
    gpe = torch.cat([torch.sin(frames.t[..., None] * w), torch.cos(frames.t[..., None] * w)], -1).float()
    want = m.speech_norm(c * x + mpe) + gpe
    assert torch.allclose(m.embed_speech(speech, frames), want, atol=1e-5)
    # Vaswani initialisation, learnable
    assert m.gpe.omega.requires_grad and m.gpe.omega.shape == (1, 16)
    assert m.mpe.omega.shape == (3, 16)
    assert m.gpe.omega[0, 0].item() == pytest.approx(1.0)
    # use_gpe False adds none (positions from the attention's distance bias)
    live = BodyFormer(small(relative_bias=True, use_gpe=False)).eval()
    live.load_state_dict(m.state_dict())
    assert torch.allclose(live.embed_speech(speech, frames), m.speech_norm(c * x + mpe), atol=1e-5)
    assert m.gpe.omega[0, 1].item() == pytest.approx(10000 ** (-2 / 32))


def test_forward_shapes_posterior_prior_and_gradients():
    cfg = small()
    m = BodyFormer(cfg)
    speech, pose, frames = batch()
    enc, dec, cross = sequence_masks(12, "streaming", cfg.window_frames, 2, slopes=m.attention_slopes())
    prev = torch.zeros_like(pose)
    prev[:, 1:] = pose[:, :-1]
    is_start = torch.zeros(2, 12, dtype=torch.bool)
    is_start[:, 0] = True
    out = m(speech, frames, prev, enc, dec, cross, target_pose=pose, is_start=is_start)
    assert out["pose"].shape == pose.shape
    assert out["mu_q"].shape == (2, 32) and out["logvar_q"].shape == (2, 32)
    loss = losses.joint_loss(out["pose"], pose) + losses.kl_diag(out["mu_q"], out["logvar_q"],
                                                                 *m.prior_params())
    loss.backward()
    for name in ("posterior.seed", "prior_mu", "prior_logvar", "gpe.omega", "mpe.omega", "start",
                 "speech_in.fc1.weight", "dec_layers.0.cross_attn.q.weight"):
        assert dict(m.named_parameters())[name].grad is not None, name
    g = torch.Generator().manual_seed(0)
    assert m.sample_prior(g, 3).shape == (3, 32)


def test_eta_changes_the_output_and_the_pretraining_paths_bypass_what_they_should():
    cfg = small(dropout=0.0)
    m = BodyFormer(cfg).eval()
    speech, pose, frames = batch()
    enc, dec, cross = sequence_masks(12, "streaming", 8, 0, slopes=m.attention_slopes())
    a = m(speech, frames, pose, enc, dec, cross, eta=torch.zeros(2, 32))["pose"]
    b = m(speech, frames, pose, enc, dec, cross, eta=torch.randn(2, 32))["pose"]
    assert (a - b).abs().max() > 1e-3
    # MSM: speech head shape; MMM: no cross-attention, so speech cannot matter
    assert m.reconstruct_speech(speech, frames, enc).shape == speech.shape
    r1 = m.reconstruct_motion(pose, frames, dec)
    with torch.no_grad():
        m.dec_layers[0].cross_attn.q.weight.add_(1.0)
    r2 = m.reconstruct_motion(pose, frames, dec)
    assert torch.equal(r1, r2)


@pytest.mark.parametrize("flag,dims", [("use_audio", slice(0, 27)), ("use_words", slice(27, 59))])
def test_ablations_remove_their_inputs(flag, dims):
    m = BodyFormer(small(**{flag: False})).eval()
    speech, _, frames = batch()
    enc, _, _ = sequence_masks(12, "streaming", 8, 0, slopes=m.attention_slopes())
    changed = speech.clone()
    changed[..., dims] += 3.0
    assert torch.equal(m.encode(speech, frames, enc), m.encode(changed, frames, enc))
    full = BodyFormer(small()).eval()
    assert not torch.equal(full.encode(speech, frames, enc), full.encode(changed, frames, enc))


def test_no_mpe_ablation_ignores_the_mode():
    m = BodyFormer(small(use_mpe=False)).eval()
    assert m.mpe is None
    speech, _, frames = batch()
    other = Frames(frames.t, (frames.mode + 1) % 3, frames.tprime + 5)
    assert torch.equal(m.embed_speech(speech, frames), m.embed_speech(speech, other))


def test_paper_config_builds_and_takes_a_training_step():
    cfg = get_config("paper")
    torch.manual_seed(0)
    m = BodyFormer(cfg)
    assert count_parameters(m) > 30_000_000
    T = 6
    speech, pose, frames = batch(B=1, T=T, pose_dim=cfg.pose_dim)
    enc, dec, cross = sequence_masks(T, "streaming", cfg.window_frames, 1, slopes=m.attention_slopes())
    opt = torch.optim.AdamW(m.parameters(), lr=1e-4, weight_decay=1e-2)
    out = m(speech, frames, pose, enc, dec, cross, target_pose=pose)
    loss = losses.total_loss(losses.joint_loss(out["pose"], pose),
                             losses.magnitude_loss(out["pose"], pose),
                             losses.kl_diag(out["mu_q"], out["logvar_q"], *m.prior_params()), 0.2)
    before = m.pose_out.weight.detach().clone()
    loss.backward()
    opt.step()
    assert torch.isfinite(loss) and not torch.equal(before, m.pose_out.weight)


def test_gpe_gradient_comes_from_positions_within_the_sequence_not_the_offset():
    from bodyformer.model.bodyformer import LearnableSinusoid
    g = LearnableSinusoid(8)
    t = torch.arange(10)[None] + 2 ** 19
    a = g(t)
    b = g(t, origin=t[:, :1])
    assert torch.allclose(a, b, atol=1e-5)                   # same value
    b.sum().backward()
    grad_origin = g.omega.grad.clone()
    g.omega.grad = None
    g(t - 2 ** 19).sum().backward()                           # as if the sequence started at 0
    assert grad_origin.abs().max() < 1e3                      # not ~ 2^19 times the phase gradient
