"""The gesture-exemplar loss (model/exemplars.py): onsets, the bank, and a loss that prefers any real
gesture of the right class to the average of several."""
import numpy as np
import torch

from bodyformer.model import exemplars


def test_lexicon_onsets_are_label_run_starts_spaced_and_inside_the_valid_frames():
    kw = np.zeros(100, np.int64)
    kw[15:20] = 2          # onset 15
    kw[25:30] = 1          # 10 frames later: closer than min_gap, skipped
    kw[40:45] = 3          # onset 40
    kw[92:96] = 1          # its window leaves the sequence
    assert exemplars.lexicon_onsets(kw, half=10, min_gap=20) == [(15, 2), (40, 3)]
    valid = np.ones(100, bool)
    valid[45:] = False                                   # a padded crop: 40's window is not all real
    assert exemplars.lexicon_onsets(kw, valid, half=10, min_gap=20) == [(15, 2)]
    kw[0:5] = 1                                          # a word already under way at frame 0 is no onset
    assert exemplars.lexicon_onsets(kw, half=10, min_gap=20)[0] == (15, 2)


def _bank_clips(rng, T=200, D=9):
    """Clips whose gestures are one of two shapes per class (class 1: +a or -a on dim 0; class 2: +b
    or -b on dim 1), placed at random, on a small noise floor."""
    clips = []
    for i in range(6):
        pose = rng.normal(scale=0.05, size=(T, D)).astype(np.float32)
        kw = np.zeros(T, np.int64)
        for k, t in enumerate(range(20, T - 20, 40)):
            cls = 1 + (i + k) % 2
            sign = 1.0 if rng.random() < 0.5 else -1.0
            pose[t - 5:t + 6, cls - 1] += sign * np.hanning(11).astype(np.float32) * 2.0
            kw[t:t + 4] = cls
        clips.append({"pose": pose, "keyword": kw})
    return clips


def test_the_loss_prefers_one_real_gesture_of_the_class_to_the_average_of_two():
    rng = np.random.default_rng(0)
    clips = _bank_clips(rng)
    D = clips[0]["pose"].shape[1]
    bank = exemplars.build_bank(clips, np.zeros(D, np.float32), np.ones(D, np.float32), np.ones(D, np.float32),
                                half=8, min_gap=20)
    assert bank.class_ids == [1, 2] and len(bank.classes) == 6 * 4 and bank.tau > 0
    scale = torch.ones(D)
    kw = torch.zeros(1, 60, dtype=torch.long)
    kw[0, 30:34] = 1
    valid = torch.ones(1, 60, dtype=torch.bool)
    one = torch.zeros(1, 60, D)
    one[0, 25:36, 0] = torch.from_numpy(np.hanning(11).astype(np.float32) * 2.0)   # the + shape of class 1
    average = torch.zeros(1, 60, D)                                             # (+a - a) / 2 = nothing
    wrong = torch.zeros(1, 60, D)
    wrong[0, 25:36, 1] = torch.from_numpy(np.hanning(11).astype(np.float32) * 2.0)  # a class-2 gesture
    losses = {}
    for name, pred in (("one", one), ("average", average), ("wrong", wrong)):
        loss, acc, n = exemplars.exemplar_loss(pred, kw, valid, bank, scale, min_gap=20)
        assert n == 1
        losses[name] = float(loss)
    assert losses["one"] < losses["average"] < losses["wrong"]
    pred = average.clone().requires_grad_(True)
    loss, _, _ = exemplars.exemplar_loss(pred, kw, valid, bank, scale, min_gap=20)
    loss.backward()
    assert pred.grad[0, 25:36].abs().sum() > 0 and pred.grad[0, :15].abs().sum() == 0   # only the window


def test_no_onset_gives_a_zero_loss_that_still_backpropagates():
    rng = np.random.default_rng(1)
    clips = _bank_clips(rng)
    D = clips[0]["pose"].shape[1]
    bank = exemplars.build_bank(clips, np.zeros(D, np.float32), np.ones(D, np.float32), np.ones(D, np.float32))
    pred = torch.zeros(2, 40, D, requires_grad=True)
    loss, _, n = exemplars.exemplar_loss(pred, torch.zeros(2, 40, dtype=torch.long), torch.ones(2, 40, dtype=torch.bool),
                                         bank, torch.ones(D))
    assert n == 0 and float(loss.detach()) == 0.0
    loss.backward()
