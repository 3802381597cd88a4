"""Every loss on hand-computed cases (paper eq. 7-10), and the input corruptions of §3.4-3.5."""
import math

import numpy as np

import pytest
import torch

from bodyformer.model import losses

torch.set_num_threads(1)


def test_joint_loss_is_squared_error_summed_over_the_pose_and_averaged_over_frames():
    pred = torch.zeros(1, 2, 3)
    target = torch.tensor([[[1.0, 2.0, 0.0], [0.0, 0.0, 3.0]]])
    assert losses.joint_loss(pred, target).item() == pytest.approx((1 + 4 + 9) / 2)
    valid = torch.tensor([[True, False]])
    assert losses.joint_loss(pred, target, valid).item() == pytest.approx(5.0)


def test_magnitude_loss_compares_per_block_change_norms():
    # D = 3 root + 6 (one joint); T = 2 frames, one frame pair
    pred = torch.zeros(1, 2, 9)
    target = torch.zeros(1, 2, 9)
    pred[0, 1, 0:3] = torch.tensor([3.0, 4.0, 0.0])        # root moves 5
    target[0, 1, 0] = 1.0                                   # root moves 1
    target[0, 1, 3:9] = torch.tensor([2.0, 0, 0, 0, 0, 0])  # joint turns by a 6D change of norm 2
    # blocks: root (5 - 1)^2 = 16, joint (0 - 2)^2 = 4 -> mean over 2 blocks = 10
    assert losses.magnitude_loss(pred, target).item() == pytest.approx(10.0)
    assert losses.magnitude_loss(pred, target, include_root=False).item() == pytest.approx(4.0)
    # a prediction moving exactly as much as the truth, in another direction, costs nothing
    other = torch.zeros(1, 2, 9)
    other[0, 1, 1] = 1.0
    other[0, 1, 4] = 2.0
    assert losses.magnitude_loss(other, target).item() == pytest.approx(0.0, abs=1e-7)
    assert losses.magnitude_loss(pred[:, :1], target[:, :1]).item() == 0.0


def test_kl_of_diagonal_gaussians_hand_computed():
    z = torch.zeros(1, 2)
    assert losses.kl_diag(z, z, z, z).item() == pytest.approx(0.0)
    # q = N(1, 1), p = N(0, 1) per dim: 0.5 * 1 per dim, 2 dims -> 1
    assert losses.kl_diag(torch.ones(1, 2), z, z[0], z[0]).item() == pytest.approx(1.0)
    # q = N(0, e^0) vs p = N(0, e^2) in 1 dim: 0.5 * (2 - 0 + e^0 / e^2 - 1)
    want = 0.5 * (2.0 + math.exp(-2.0) - 1.0)
    got = losses.kl_diag(torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1), torch.full((1,), 2.0))
    assert got.item() == pytest.approx(want)
    # the mean over the batch
    mu = torch.tensor([[1.0], [3.0]])
    assert losses.kl_diag(mu, torch.zeros(2, 1), torch.zeros(1), torch.zeros(1)).item() == \
        pytest.approx((0.5 + 4.5) / 2)


def test_cyclical_kl_weight():
    assert losses.kl_weight(0) == pytest.approx(0.2)
    assert losses.kl_weight(5) == pytest.approx(1.6)
    assert losses.kl_weight(9.999) == pytest.approx(3.0, abs=1e-3)
    assert losses.kl_weight(10) == pytest.approx(0.2)
    assert losses.kl_weight(12.5) == pytest.approx(0.2 + 2.8 * 0.25)


def test_total_loss_weights():
    assert losses.total_loss(torch.tensor(2.0), torch.tensor(10.0), torch.tensor(1.0), 0.5).item() == \
        pytest.approx(2 + 3 + 0.5)


def test_mask_frames_modifies_20_percent_of_which_10_percent_noise():
    x = torch.ones(3, 100, 4) * 7.0
    gen = torch.Generator().manual_seed(0)
    out, mask = losses.mask_frames(x, gen)
    assert mask.sum(1).tolist() == [20, 20, 20]
    zero = (out == 0).all(-1)
    kept = (out == 7.0).all(-1)
    assert zero.sum(1).tolist() == [18, 18, 18]               # 90 % of the modified: zero
    assert (kept == ~mask).all()                               # the rest untouched
    noise = mask & ~zero
    assert noise.sum(1).tolist() == [2, 2, 2]                  # 10 %: noise
    out2, mask2 = losses.mask_frames(x, torch.Generator().manual_seed(0))
    assert torch.equal(out, out2) and torch.equal(mask, mask2)  # seeded


def test_spec_augment_zeroes_one_run_of_audio_and_one_of_words_each_at_most_20_percent():
    x = torch.ones(50, 100, 59)
    out = losses.spec_augment(x, torch.Generator().manual_seed(1), mel_dim=27)
    audio_zero = (out[..., :27] == 0).all(-1)
    word_zero = (out[..., 27:] == 0).all(-1)
    for b in range(50):
        for z in (audio_zero[b], word_zero[b]):
            idx = z.nonzero().flatten()
            assert len(idx) <= 20
            if len(idx):
                assert idx[-1] - idx[0] + 1 == len(idx)        # consecutive
    assert audio_zero.sum() > 0 and word_zero.sum() > 0
    assert not torch.equal(audio_zero, word_zero)              # drawn independently
    assert ((out == 0) | (out == 1)).all() and x.eq(1).all()   # input untouched


def test_frame_dropout_rate():
    pose = torch.ones(4, 500, 3)
    out, drop = losses.frame_dropout(pose, torch.Generator().manual_seed(0), 0.6)
    assert 0.55 < drop.float().mean().item() < 0.65
    assert (out[drop] == 0).all() and (out[~drop] == 1).all()
    out, drop = losses.frame_dropout(pose, torch.Generator().manual_seed(0), 1.0)
    assert drop.all()


def test_speed_envelope_loss_rewards_moving_at_the_right_time_not_the_exact_phase():
    """Motion only in the second half: the same motion shifted in phase costs little, the same
    motion all through (lively in silence) or none at all (still while speaking) costs much."""
    T, D = 120, 3 + 6 * 2
    t = torch.arange(T, dtype=torch.float32)[:, None]
    speaking = (t >= 60).float()

    def moving(phase, gate):
        pose = torch.zeros(T, D)
        pose[:, 3:] = gate * torch.sin(0.5 * t + phase) * torch.linspace(0.5, 1.0, D - 3)
        return pose[None]

    target = moving(0.0, speaking)
    shifted = moving(1.7, speaking)
    always = moving(0.0, torch.ones_like(speaking))
    still = torch.zeros(1, T, D)
    assert losses.speed_envelope_loss(target, target).item() == 0.0
    small = losses.speed_envelope_loss(shifted, target).item()
    assert small < 0.1 * losses.speed_envelope_loss(always, target).item()
    assert small < 0.1 * losses.speed_envelope_loss(still, target).item()
    # the per-frame joint loss cannot tell a phase shift from stillness: it prefers stillness
    assert losses.joint_loss(still, target) < losses.joint_loss(shifted, target)
    valid = torch.ones(1, T, dtype=torch.bool)
    valid[:, 90:] = False            # padding is ignored
    cut = losses.speed_envelope_loss(always[:, :90], target[:, :90]).item()
    assert abs(losses.speed_envelope_loss(always, target, valid).item() - cut) < 1e-5


def test_the_trainer_default_magnitude_weight_is_the_papers():
    from bodyformer.model import train
    assert train.PAPER_MAGNITUDE_WEIGHT == losses.WEIGHT_MAGNITUDE == 0.3


def test_raw_space_weights_make_the_joint_loss_the_raw_pose_error_at_the_same_scale():
    std = torch.tensor([0.5, 0.1, 0.002, 0.2])
    w = losses.raw_space_weights(std)
    assert float(w.mean()) == pytest.approx(1.0)
    pred = torch.tensor([[[1.0, -2.0, 3.0, 0.5]]])
    target = torch.zeros_like(pred)
    raw_error = float((((pred - target) * std) ** 2).sum())          # de-normalised squared error
    assert float(losses.joint_loss(pred, target, None, w)) == pytest.approx(raw_error / float((std ** 2).mean()))
    # the barely moving dimension (a toe) hardly counts any more; unweighted it counts as much as the rest
    assert float(losses.joint_loss(pred[..., 2:3] * 0 + 3.0, target[..., 2:3], None, w[2:3])) < 1e-3 * 9.0
    assert float(losses.joint_loss(pred, target)) == pytest.approx(1 + 4 + 9 + 0.25)


def test_within_clip_weights_make_a_per_clip_stance_weigh_little():
    """Dimension 0 is a per-clip constant (a stance: different in every clip, still within each),
    dimension 1 moves only within clips, dimension 2 half within, half between: the weights follow
    the within-clip share of each (normalised) dimension's variance, mean 1, the stance at the floor."""
    rng = np.random.default_rng(0)
    clips = []
    for k in range(6):
        n = 200
        clips.append(np.stack([np.full(n, rng.normal() * 3.0),
                               rng.normal(size=n),
                               rng.normal() + rng.normal(size=n)], axis=1))
    allp = np.concatenate(clips)
    w = losses.within_clip_weights(clips, allp.mean(0), allp.std(0)).numpy()
    assert w.mean() == pytest.approx(1.0, abs=1e-6)
    assert w[0] < 0.1 < w[2] < w[1]
    assert w[0] > 0                      # floored, not dropped: the stance is still learnt a little
