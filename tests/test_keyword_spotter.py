"""The keyword spotter: causal within its receptive field, and a fine-tune that adds one starts unchanged."""
import numpy as np
import torch

from bodyformer.model.bodyformer import BodyFormer, Frames
from bodyformer.model.config import get_config
from bodyformer.model.keyword_spotter import RECEPTIVE_FIELD, KeywordSpotter
from bodyformer.model.streaming import sequence_masks

torch.set_num_threads(1)


def test_a_frame_hears_its_receptive_field_and_nothing_later():
    torch.manual_seed(0)
    spotter = KeywordSpotter(27, 6).eval()
    mel = torch.randn(1, 80, 27)
    t = 60
    with torch.no_grad():
        base = spotter(mel)[0, t]
        for k, changes in ((t + 1, False), (t, True), (t - RECEPTIVE_FIELD + 1, True), (t - RECEPTIVE_FIELD, False)):
            other = mel.clone()
            other[0, k] += 3.0
            moved = (spotter(other)[0, t] - base).abs().max().item() > 1e-6
            assert moved == changes, (k, moved)
    assert base.shape == (7,)


def test_adding_a_spotter_leaves_the_encoder_as_it_was_until_trained():
    cfg = get_config("live", d_model=32, n_heads=4, n_set_heads=4, n_enc_layers=1, n_dec_layers=1,
                     d_ff=64, pose_dim=15, window_frames=16)
    torch.manual_seed(0)
    m = BodyFormer(cfg).eval()
    speech = torch.randn(1, 40, 59)
    frames = Frames.make(torch.ones(40, dtype=torch.long), torch.arange(40))
    mask, _, _ = sequence_masks(40, "streaming", 16, 0)
    with torch.no_grad():
        before = m.encode(speech, frames, mask)
        m.cfg = cfg.replace(n_keyword_classes=6)
        m.add_keyword_spotter(6)
        after = m.encode(speech, frames, mask)
        assert (after - before).abs().max().item() < 1e-5     # a zero way in: the same states
        m.keyword_in.weight.normal_()                        # once its way in is open, it counts
        assert (m.encode(speech, frames, mask) - before).abs().max().item() > 1e-3
    logits = m.spot_keywords(speech)
    assert logits.shape == (1, 40, 7) and np.isfinite(logits.detach().numpy()).all()


def test_a_stream_of_steps_equals_the_whole_sequence_pass():
    """step() with the per-layer state, one frame or a few at a time, gives the whole pass's logits."""
    torch.manual_seed(1)
    spotter = KeywordSpotter(27, 6).eval()
    mel = torch.randn(2, 70, 27)
    with torch.no_grad():
        whole = spotter(mel)
        state, parts, t = spotter.initial_state(2), [], 0
        for size in (1, 1, 3, 1, 5, 20, 1, 38):
            logits, state = spotter.step(mel[:, t:t + size], state)
            parts.append(logits)
            t += size
    assert t == 70
    assert (torch.cat(parts, 1) - whole).abs().max().item() < 1e-5
    assert [s.shape[-1] for s in state] == [2 * d for d in (1, 2, 4, 8, 1, 2)]


def test_delayed_logits_are_the_same_frames_later_after_no_lexicon_word():
    from bodyformer.model.keyword_spotter import delay_logits

    logits = torch.randn(3, 10, 4)
    late = delay_logits(logits, torch.tensor([0, 3, 12]))
    assert torch.equal(late[0], logits[0])
    assert torch.equal(late[1, 3:], logits[1, :7])
    probs = torch.softmax(late, dim=-1)
    assert torch.allclose(probs[1, :3, 0], torch.ones(3)) and torch.allclose(probs[2, :, 0], torch.ones(10))
