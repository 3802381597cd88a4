"""Checkpoints: round trip gives identical outputs; bad files end in one UserError, nothing executed."""
import os

import numpy as np
import pytest
import torch

from bodyformer.model.bodyformer import BodyFormer
from bodyformer.model.checkpoint import (DEFAULT_CHECKPOINT, default_checkpoint_path, load_checkpoint,
                                         read_checkpoint_dict, save_checkpoint, weights_digest)
from bodyformer.model.config import get_config
from bodyformer.model.errors import UserError
from bodyformer.model.streaming import generate

torch.set_num_threads(1)


def tiny():
    cfg = get_config("live", d_model=32, n_heads=4, n_set_heads=4, n_enc_layers=1, n_dec_layers=1,
                     d_ff=64, pose_dim=15, window_frames=8)
    torch.manual_seed(0)
    return BodyFormer(cfg), cfg


STATS = {"pose_mean": np.zeros(15), "pose_std": np.ones(15),
         "speech_mean": np.zeros(59), "speech_std": np.ones(59)}
PCA = {"mean": np.zeros(10, np.float32), "components": np.ones((32, 10), np.float32)}
SKELETON = {"joints": ["Hips", "Spine"], "parents": [-1, 0], "offsets_m": [[0, 0, 0], [0, 0.1, 0]]}


def saved(tmp_path, **kw):
    model, cfg = tiny()
    path = save_checkpoint(tmp_path / "m.pt", model, cfg, STATS, PCA, SKELETON,
                           trained={"stages": {"crossmodal": 3}}, **kw)
    return path, model


def test_round_trip_gives_identical_outputs(tmp_path):
    path, model = saved(tmp_path)
    ck = load_checkpoint(path)
    assert ck.config == model.cfg
    assert ck.skeleton == SKELETON and ck.trained == {"stages": {"crossmodal": 3}}
    assert ck.lookahead_range == (0, 20)
    assert ck.pca["components"].shape == (32, 10)
    assert ck.stats["speech_std"].shape == (59,)
    rng = np.random.default_rng(0)
    speech = rng.normal(size=(20, 59)).astype(np.float32)
    modes, tprime = np.zeros(20, int), np.arange(20)
    a = generate(model, speech, modes, tprime, seed=3)
    b = generate(ck.model, speech, modes, tprime, seed=3)
    assert np.array_equal(a, b)
    # weights_only reads it; no temp file is left behind
    torch.load(path, weights_only=True)
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_default_checkpoint_path_is_in_the_package_assets():
    assert default_checkpoint_path() == DEFAULT_CHECKPOINT
    assert DEFAULT_CHECKPOINT.name == "bodyformer-live.pt" and DEFAULT_CHECKPOINT.parent.name == "assets"


def test_missing_corrupt_and_truncated_files(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all" * 10)
    with pytest.raises(UserError, match=r"not a BodyFormer checkpoint \(not a PyTorch file\)"):
        load_checkpoint(junk)
    path, _ = saved(tmp_path)
    data = path.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match=r"not a readable BodyFormer checkpoint \(corrupt, truncated or not "
                                        r"weights-only: [^.]*\)\.$"):
        load_checkpoint(cut)
    flipped = bytearray(data)
    mid = len(flipped) // 2
    flipped[mid:mid + 64] = bytes(64)
    bad = tmp_path / "flipped.pt"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(UserError):
        load_checkpoint(bad)


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_that_would_run_code_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"format": "bodyformer-live", "version": 1, "payload": _RunsCode(marker)}, evil)
    with pytest.raises(UserError, match="not a readable"):
        load_checkpoint(evil)
    assert not marker.exists()


def _rewrite(path, change, rehash=True):
    """Change a checkpoint as a consistent (but wrong) writer would: checksum recomputed."""
    data = torch.load(path, weights_only=True)
    change(data)
    if rehash and "state_dict" in data:
        data["weights_sha256"] = weights_digest(data["state_dict"])
    torch.save(data, path)


def test_weights_that_do_not_match_their_checksum_are_corrupt(tmp_path):
    path, _ = saved(tmp_path)
    _rewrite(path, lambda d: d["state_dict"]["pose_out.bias"].add_(1.0), rehash=False)
    with pytest.raises(UserError, match="corrupt"):
        load_checkpoint(path)


@pytest.mark.parametrize("change,match", [
    (lambda d: d.update(version=2), "version 2"),
    (lambda d: d.update(format="something-else"), "not a BodyFormer checkpoint"),
    (lambda d: d.pop("pose_std"), "missing"),
    (lambda d: d["config"].update(d_model=64), "shape"),
    (lambda d: d["config"].update(n_dec_layers=2), "do not match"),
    (lambda d: d["config"].update(colour="red"), "unknown model config"),
    (lambda d: d.update(pose_mean=torch.zeros(7)), "pose_mean has shape"),
    (lambda d: d["state_dict"]["pose_out.weight"].fill_(float("nan")), "non-finite"),
    (lambda d: d.update(pca={"mean": torch.zeros(10), "components": torch.zeros(5, 10)}), "pca"),
    (lambda d: d.update(lookahead_range=[5, 1]), "lookahead_range"),
])
def test_mismatched_checkpoints_raise_one_sentence(tmp_path, change, match):
    path, _ = saved(tmp_path)
    _rewrite(path, change)
    with pytest.raises(UserError, match=match) as info:
        load_checkpoint(path)
    assert "\n" not in str(info.value)


def test_extra_state_must_be_plain(tmp_path):
    model, cfg = tiny()
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "x.pt", model, cfg, STATS, None, {}, extra={"obj": object()})
    path = save_checkpoint(tmp_path / "y.pt", model, cfg, STATS, None, {},
                           extra={"resume": {"step": 3, "opt": {"lr": 0.1, "t": torch.zeros(2)}}})
    ck = load_checkpoint(path)
    assert ck.pca is None and ck.extra["resume"]["step"] == 3
    assert read_checkpoint_dict(path)["format"] == "bodyformer-live"
