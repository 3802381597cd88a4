"""Streaming form: masks, chunked/cached computation equals the full masked pass, causality,
unbounded positions, seeds (Decisions 2, 3, 9)."""
import numpy as np
import pytest
import torch

from bodyformer.model.bodyformer import BodyFormer, Frames
from bodyformer.model.config import get_config
from bodyformer.model.streaming import (StepMasks, StreamingEncoder, StreamingGenerator, band_mask,
                                        eta_draw_frames, eta_schedule, generate, sequence_masks)

torch.set_num_threads(1)
W = 16          # a short window so that sequences longer than W exercise the trimming
POSE_DIM = 15


def tiny_model(seed=0, **kw):
    if kw.get("relative_bias"):
        kw.setdefault("use_gpe", False)        # the distance-biased form: no absolute positions
    cfg = get_config("live", d_model=32, n_heads=4, n_set_heads=4, n_enc_layers=2, n_dec_layers=2,
                     d_ff=64, pose_dim=POSE_DIM, window_frames=W, **kw)
    torch.manual_seed(seed)
    m = BodyFormer(cfg).eval()
    with torch.no_grad():          # a non-trivial prior so that seeds matter visibly
        m.prior_mu.normal_()
    return m


def inputs(T, seed=1):
    rng = np.random.default_rng(seed)
    speech = rng.normal(size=(T, 59)).astype(np.float32)
    modes = np.array(([0] * 7 + [1] * 9 + [2] * 8) * (T // 24 + 1))[:T]
    tprime = np.zeros(T, np.int64)
    for t in range(1, T):
        tprime[t] = 0 if modes[t] != modes[t - 1] else min(tprime[t - 1] + 1, 200)
    return speech, modes, tprime


def test_band_masks_match_the_decision():
    enc, dec, cross = sequence_masks(30, "streaming", window=5, lookahead=2)
    i = 20
    assert enc[i].nonzero().flatten().tolist() == [16, 17, 18, 19, 20]
    assert dec[i].nonzero().flatten().tolist() == [16, 17, 18, 19, 20]
    assert cross[i].nonzero().flatten().tolist() == [16, 17, 18, 19, 20, 21, 22]
    enc, dec, cross = sequence_masks(30, "offline", window=5, lookahead=2)
    assert enc.all() and cross.all()
    assert dec[i].nonzero().flatten().tolist() == list(range(21))


def test_the_relative_bias_penalises_distance_inside_the_same_band():
    """A float mask: 0 at the query's own frame, -slope_h * |i - j| inside the band, -inf outside;
    nearer heads fall off faster; padded keys are hidden as in the boolean form."""
    from bodyformer.model.bodyformer import relative_slopes
    slopes = relative_slopes(4)
    assert slopes.tolist() == [0.25, 0.0625, 0.015625, 0.00390625]
    plain = sequence_masks(30, "streaming", window=5, lookahead=2)
    biased = sequence_masks(30, "streaming", window=5, lookahead=2, slopes=slopes)
    for b, p in zip(biased, plain):
        assert b.shape == (1, 4, 30, 30) and b.dtype == torch.float32
        assert torch.equal(torch.isfinite(b[0, 0]), p)
    cross = biased[2][0]
    assert cross[:, 20, 20].tolist() == [0.0] * 4
    assert cross[0, 20, 22].item() == pytest.approx(-0.5) and cross[0, 20, 16].item() == pytest.approx(-1.0)
    assert (cross[0, 20, 16:23] <= cross[3, 20, 16:23]).all()
    valid = torch.tensor([[True] * 6 + [False] * 4])
    enc, _, _ = sequence_masks(10, "offline", 4, 1, valid, slopes=slopes)
    assert enc.shape == (1, 4, 10, 10) and torch.isinf(enc[0, :, 2, 6:]).all()
    assert torch.isfinite(enc[0, :, 8, 8]).all()                 # a padded frame still sees itself


def test_a_streams_step_masks_are_the_band_masks_and_repeat_once_the_caches_are_full():
    from bodyformer.model.bodyformer import relative_slopes
    for slopes in (None, relative_slopes(4)):
        masks = StepMasks(slopes)
        for q0, n_q, k0, n_k, past, future in [(7, 1, 0, 8, 4, 0), (40, 3, 25, 18, 15, 2), (5, 1, 0, 9, None, None),
                                               (300, 1, 285, 16, None, 0)]:
            got = masks(q0, n_q, k0, n_k, past, future)
            want = band_mask(torch.arange(q0, q0 + n_q), torch.arange(k0, k0 + n_k), past, future, slopes)
            assert torch.equal(got, want)
            assert masks(q0 + 1000, n_q, k0 + 1000, n_k, past, future) is got     # kept, not made again
    # a stream past its window: the encoder and decoder ask for the same masks frame after frame
    model = tiny_model(relative_bias=True)
    gen = StreamingGenerator(model, lookahead_frames=2)
    speech, modes, tprime = inputs(3 * W)
    for t in range(3 * W):
        gen.push(speech[t], modes[t], tprime[t])
    kept_enc, kept_dec = len(gen.encoder.masks.kept), len(gen.decoder.masks.kept)
    for t in range(W):
        gen.push(speech[t], modes[t], tprime[t])
    assert (len(gen.encoder.masks.kept), len(gen.decoder.masks.kept)) == (kept_enc, kept_dec)
    assert kept_enc <= W + 1 and kept_dec <= 2 * (W + 3)


def test_padded_keys_are_hidden_and_no_row_is_empty():
    valid = torch.tensor([[True] * 6 + [False] * 4])
    enc, dec, cross = sequence_masks(10, "offline", 4, 1, valid)
    assert not enc[0, 2, 6:].any()               # a real frame never sees padding
    assert enc[0].any(-1).all() and dec[0].any(-1).all() and cross[0].any(-1).all()


@pytest.mark.parametrize("chunk", [1, 3, 7])
@pytest.mark.parametrize("relative_bias,keywords", [(True, False), (False, False), (True, True)])
def test_chunked_streaming_encoder_equals_full_masked_pass(chunk, relative_bias, keywords):
    m = tiny_model(relative_bias=relative_bias, n_keyword_classes=6 if keywords else 0)
    if keywords:                    # the spotter's way in starts at zero: open it so that it counts
        with torch.no_grad():
            m.keyword_in.weight.normal_()
    T = 3 * W + 5
    speech, modes, tprime = inputs(T)
    frames = Frames.make(torch.tensor(modes), torch.tensor(tprime), 1000)
    enc_mask, _, _ = sequence_masks(T, "streaming", W, 0, slopes=m.attention_slopes())
    with torch.no_grad():
        full = m.encode(torch.tensor(speech)[None], frames, enc_mask)[0]
        enc = StreamingEncoder(m, W)
        parts = [enc.step(torch.tensor(speech[s:s + chunk]), frames.slice(s, s + chunk))
                 for s in range(0, T, chunk)]
    stream = torch.cat(parts)
    assert stream.shape == full.shape
    assert (stream - full).abs().max().item() <= 1e-4
    assert enc.caches[0][0].shape[2] == W - 1       # the cache stays bounded


@pytest.mark.parametrize("lookahead", [0, 2])
@pytest.mark.parametrize("relative_bias", [True, False])
def test_cached_decoding_equals_teacher_forced_full_forward(lookahead, relative_bias):
    """KV-cached autoregressive decoding == one masked forward pass fed the same previous poses."""
    m = tiny_model(relative_bias=relative_bias)
    T, L = 2 * W + 9, lookahead
    speech, modes, tprime = inputs(T)
    out = generate(m, speech, modes, tprime, seed=3, lookahead=L)
    etas = eta_schedule(m, modes, seed=3)
    sp = np.concatenate([speech, np.zeros((L, 59), np.float32)])
    md = np.concatenate([modes, [modes[-1]] * L])
    tp = np.concatenate([tprime, [tprime[-1]] * L])
    frames = Frames.make(torch.tensor(md), torch.tensor(tp), 0)
    enc, dec, cross = sequence_masks(T + L, "streaming", W, L, slopes=m.attention_slopes())
    prev = torch.zeros(1, T + L, POSE_DIM)
    n = min(T, T + L - 1)
    prev[0, 1:1 + n] = torch.tensor(out[:n])
    is_start = torch.zeros(1, T + L, dtype=torch.bool)
    is_start[0, 0] = True
    eta = torch.cat([etas, etas[-1:].expand(L, -1)])[None]
    with torch.no_grad():
        full = m(torch.tensor(sp)[None], frames, prev, enc, dec, cross, eta=eta, is_start=is_start)
    assert np.abs(full["pose"][0, :T].numpy() - out).max() <= 1e-4


@pytest.mark.parametrize("chunk", [1, 4])
@pytest.mark.parametrize("relative_bias", [True, False])
def test_streaming_generator_equals_generate(chunk, relative_bias):
    m = tiny_model(relative_bias=relative_bias)
    T, L = 2 * W + 11, 2
    speech, modes, tprime = inputs(T)
    ref = generate(m, speech, modes, tprime, seed=5, lookahead=L, start_frame=777)
    g = StreamingGenerator(m, lookahead_frames=L, seed=5, start_frame=777)
    got = []
    for s in range(0, T, chunk):
        ready = g.push_chunk(speech[s:s + chunk], modes[s:s + chunk], tprime[s:s + chunk])
        for idx, _ in ready:                       # pose t leaves once frame t + L is in
            assert idx <= s + len(speech[s:s + chunk]) - 1 - L
        got += ready
    assert len(got) == T - L
    got += g.finish()
    assert [i for i, _ in got] == list(range(T))
    poses = np.stack([p for _, p in got])
    assert poses.shape == (T, POSE_DIM) and poses.dtype == np.float32
    assert np.abs(poses - ref).max() <= 1e-4
    # caches stay bounded by the window
    assert g.encoder.caches[0][0].shape[2] <= W - 1
    assert g.decoder.self_caches[0][0].shape[2] <= W - 1
    assert len(g.decoder.memory_idx) <= W + L


@pytest.mark.parametrize("keywords", [False, True])
def test_an_empty_chunk_gives_no_poses_and_changes_nothing(keywords):
    m = tiny_model(relative_bias=True, n_keyword_classes=6 if keywords else 0)
    T, L = 12, 1
    speech, modes, tprime = inputs(T)
    ref = StreamingGenerator(m, lookahead_frames=L, seed=3)
    want = ref.push_chunk(speech[:5], modes[:5], tprime[:5]) + ref.push_chunk(speech[5:], modes[5:], tprime[5:])
    want += ref.finish()
    g = StreamingGenerator(m, lookahead_frames=L, seed=3)
    empty = (np.zeros((0, 59), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64))
    assert g.push_chunk(*empty) == []                 # before the first frame
    got = g.push_chunk(speech[:5], modes[:5], tprime[:5])
    assert g.push_chunk(*empty) == [] and g.push_chunk(np.zeros((0, 59), np.float32), [], []) == []
    got += g.push_chunk(speech[5:], modes[5:], tprime[5:]) + g.finish()
    assert [i for i, _ in got] == [i for i, _ in want] == list(range(T))
    assert np.array_equal(np.stack([p for _, p in got]), np.stack([p for _, p in want]))


@pytest.mark.parametrize("speech_frames, n_modes, n_tprime", [(4, 3, 4), (4, 4, 3), (3, 4, 4), (0, 1, 1)])
def test_a_chunk_whose_lengths_disagree_is_a_value_error(speech_frames, n_modes, n_tprime):
    g = StreamingGenerator(tiny_model(), lookahead_frames=1)
    with pytest.raises(ValueError, match="push_chunk needs speech of shape"):
        g.push_chunk(np.zeros((speech_frames, 59), np.float32), [1] * n_modes, [0] * n_tprime)
    assert g.n_in == 0 and not g.pending               # nothing was taken in


def test_streaming_mask_ignores_the_future_beyond_lookahead_offline_does_not():
    T, L, cut = 40, 2, 25
    speech, modes, tprime = inputs(T)
    changed = speech.copy()
    changed[cut:] += 5.0
    m = tiny_model()
    a = generate(m, speech, modes, tprime, seed=0, lookahead=L)
    b = generate(m, changed, modes, tprime, seed=0, lookahead=L)
    assert np.array_equal(a[:cut - L], b[:cut - L])           # poses < cut - L never saw frame cut
    assert np.abs(a[cut - L:] - b[cut - L:]).max() > 1e-3     # pose cut - L looks ahead to it
    off = tiny_model(mask="offline")
    a = generate(off, speech, modes, tprime, seed=0)
    b = generate(off, changed, modes, tprime, seed=0)
    assert np.abs(a[:5] - b[:5]).max() > 1e-3                 # the offline model sees the future


def test_frame_100000_decodes_as_well_as_frame_100():
    m = tiny_model()
    speech, modes, tprime = inputs(60)
    early = generate(m, speech, modes, tprime, seed=0, lookahead=1, start_frame=100)
    late = generate(m, speech, modes, tprime, seed=0, lookahead=1, start_frame=100_000)
    assert np.isfinite(late).all()
    assert abs(late.std() - early.std()) < 0.5 * early.std()
    assert abs(late.mean() - early.mean()) < 0.5 * early.std() + 0.1
    # the GPE phase is float64: t and t+1 at t = 100,000 are as distinct as at t = 100
    gpe = m.gpe
    d_early = (gpe(torch.tensor([101])) - gpe(torch.tensor([100]))).norm()
    d_late = (gpe(torch.tensor([100_001])) - gpe(torch.tensor([100_000]))).norm()
    assert abs(d_early - d_late) < 1e-4


def test_without_gpe_the_motion_does_not_depend_on_the_absolute_frame():
    """use_gpe False: positions come from distances alone, so a stream that starts at frame
    1,000,000 moves exactly as one that starts at 0; with GPE it does not."""
    m = tiny_model(relative_bias=True)
    assert not m.cfg.use_gpe and m.cfg.relative_bias
    speech, modes, tprime = inputs(40)
    a = generate(m, speech, modes, tprime, seed=0, lookahead=1, start_frame=0)
    b = generate(m, speech, modes, tprime, seed=0, lookahead=1, start_frame=1_000_000)
    assert np.abs(a - b).max() <= 1e-5
    g = tiny_model()
    a = generate(g, speech, modes, tprime, seed=0, lookahead=1, start_frame=0)
    b = generate(g, speech, modes, tprime, seed=0, lookahead=1, start_frame=1_000_000)
    assert np.abs(a - b).max() > 1e-3


def test_gpe_off_needs_the_relative_bias():
    from bodyformer.model.errors import UserError
    with pytest.raises(UserError, match="relative_bias"):
        get_config("live", use_gpe=False, relative_bias=False)


def test_same_seed_same_motion_other_seed_other_motion():
    m = tiny_model()
    speech, modes, tprime = inputs(40)
    a = generate(m, speech, modes, tprime, seed=1)
    b = generate(m, speech, modes, tprime, seed=1)
    c = generate(m, speech, modes, tprime, seed=2)
    assert np.array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_variety_shrinks_each_draw_toward_the_prior_mean_and_zero_makes_every_seed_alike():
    """--variety v: eta = mu + v * sigma * n, the same n for the same seed; at 0 two seeds give one
    motion, and the streaming generator draws as `generate` does at every variety."""
    m = tiny_model()
    mu, _ = m.prior_params()
    full = m.sample_prior(torch.Generator().manual_seed(3), 2)
    half = m.sample_prior(torch.Generator().manual_seed(3), 2, scale=0.5)
    torch.testing.assert_close(half - mu, 0.5 * (full - mu))
    speech, modes, tprime = inputs(40)
    a = generate(m, speech, modes, tprime, seed=1, variety=0.0)
    b = generate(m, speech, modes, tprime, seed=2, variety=0.0)
    np.testing.assert_allclose(a, b, atol=1e-6)
    c = generate(m, speech, modes, tprime, seed=1, variety=0.5)
    d = generate(m, speech, modes, tprime, seed=2, variety=0.5)
    e = generate(m, speech, modes, tprime, seed=2, variety=1.0)
    assert np.abs(c - d).max() > 1e-3 and not np.allclose(d, e, atol=1e-4)
    g = StreamingGenerator(m, lookahead_frames=1, seed=2, variety=0.5)
    got = g.push_chunk(speech, modes, tprime) + g.finish()
    np.testing.assert_allclose(np.stack([p for _, p in sorted(got, key=lambda x: x[0])]), d, atol=1e-4)


def test_eta_is_drawn_at_start_and_every_ns_to_ss_change():
    modes = [0, 0, 1, 1, 2, 0, 2, 0, 0, 1]
    assert eta_draw_frames(modes).nonzero()[0].tolist() == [0, 2, 6, 9]
    assert eta_draw_frames(modes, "offline").nonzero()[0].tolist() == [0]
    m = tiny_model()
    etas = eta_schedule(m, modes, seed=4)
    assert torch.equal(etas[2], etas[5]) and not torch.equal(etas[1], etas[2])


def test_a_speech_only_decoder_is_fed_no_poses_at_inference_as_in_training():
    """feed_previous_pose=False (`train --motion-dropout 1`): cached decoding equals the full pass
    with every previous pose zero, and it does not equal the pass fed the generated poses."""
    m = tiny_model(feed_previous_pose=False)
    T = W + 9
    speech, modes, tprime = inputs(T)
    out = generate(m, speech, modes, tprime, seed=3, lookahead=0)
    frames = Frames.make(torch.tensor(modes), torch.tensor(tprime), 0)
    enc, dec, cross = sequence_masks(T, "streaming", W, 0, slopes=m.attention_slopes())
    is_start = torch.zeros(1, T, dtype=torch.bool)
    is_start[0, 0] = True
    eta = eta_schedule(m, modes, seed=3)[None]
    fed = torch.zeros(1, T, POSE_DIM)
    fed[0, 1:] = torch.tensor(out[:-1])
    with torch.no_grad():
        zero = m(torch.tensor(speech)[None], frames, torch.zeros(1, T, POSE_DIM), enc, dec, cross,
                 eta=eta, is_start=is_start)["pose"][0].numpy()
        with_poses = m(torch.tensor(speech)[None], frames, fed, enc, dec, cross,
                       eta=eta, is_start=is_start)["pose"][0].numpy()
    assert np.abs(zero - out).max() <= 1e-4
    assert np.abs(with_poses - out).max() > 1e-2
