"""`bodyformer eval` on the tiny dataset with a train/test manifest and the tiny trained checkpoint."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bodyformer.model import evaluate as ev
from bodyformer.model.motion_features import (WINDOW_FRAMES, load_extractor, motion_windows,
                                              train_extractor)

BIN = Path(sys.executable).parent / "bodyformer"
STEPS = "150"
SYSTEM_FIELDS = {"kind", "description", "lookahead_ms", "predict_words", "seeds", "fgd", "fgd_pooled", "fgd_upper", "maje_cm",
                 "velocity", "speed_ratio", "diversity_cm", "diversity_upper_cm", "beat_alignment", "beats", "semantics_rate",
                 "semantics_events", "semantics_interval95", "semantics_per_class"}
TOP_FIELDS = {"command", "data", "split", "clips", "audio_s", "frames", "seeds", "variety", "lookahead_ms",
              "stance_keep", "checkpoint",
              "offline_checkpoint", "extractor", "semantics", "ground_truth_velocity", "systems", "wall_s"}


@pytest.fixture(scope="module")
def eval_dataset(tiny_dataset, tmp_path_factory):
    """A copy of the tiny dataset whose manifest puts clip00 in train and clip01, clip02 in test."""
    root = tmp_path_factory.mktemp("evalds") / "ds"
    shutil.copytree(tiny_dataset, root)
    splits = {"clip00": "train", "clip01": "test", "clip02": "test"}
    (root / "manifest.json").write_text(json.dumps({"clips": [{"name": n, "split": s} for n, s in splits.items()]}))
    return root


@pytest.fixture(scope="module")
def result(eval_dataset, tiny_checkpoint):
    from bodyformer.model.synth import load_model

    return ev.evaluate(load_model(tiny_checkpoint), eval_dataset, split="test", seeds=2, extractor_steps=int(STEPS),
                       progress=False)


def run_cli(*args):
    return subprocess.run([str(BIN), "eval", *map(str, args)], capture_output=True, text=True, timeout=300)


def test_ground_truth_scores_zero_and_baselines_do_not(result):
    s = result["systems"]
    assert s["ground_truth"]["fgd"] < 1e-3 and s["ground_truth"]["fgd_pooled"] < 1e-3
    assert s["ground_truth"]["maje_cm"] == 0.0
    assert s["ground_truth"]["fgd_upper"] < 1e-3 and s["mean_pose"]["fgd_upper"] > 1e-3
    assert Path(result["extractor"]["upper_path"]).name == "fgd-extractor-upper.pt"
    assert s["unmatched"]["fgd"] > 1e-3 and s["unmatched"]["maje_cm"] > 0
    assert s["mean_pose"]["fgd"] > s["unmatched"]["fgd"]            # no motion at all is furthest from real motion
    assert s["mean_pose"]["maje_cm"] > 0
    for mode in ("NS", "SS", "LS"):
        assert s["mean_pose"]["velocity"][mode]["mean"] == 0.0
    assert s["mean_pose"]["beat_alignment"] == 0.0                  # a still body has no kinematic beats


def test_the_truth_at_the_mean_stance_differs_from_it_only_in_stance(result):
    # the ground truth's own upper body in the hips' frame, so nothing there to tell apart; the
    # stance (hips' rotation, legs) is the training mean's, which no clip of the tiny set holds
    s = result["systems"]
    mine = s["truth_at_mean_stance"]
    assert mine["kind"] == "baseline" and mine["diversity_cm"] is None
    assert mine["fgd_upper"] < 1e-3
    assert mine["maje_cm"] > 0 and mine["fgd"] > 1e-3


def test_truth_at_mean_stance_replaces_the_stance_values_only():
    gt = np.arange(24, dtype=np.float32).reshape(3, 8)
    mean = -np.ones(8, np.float32)
    dims = np.array([3, 4, 7])
    out = ev.truth_at_mean_stance(gt, mean, dims)
    assert (out[:, dims] == -1).all()
    keep = [i for i in range(8) if i not in dims]
    np.testing.assert_array_equal(out[:, keep], gt[:, keep])
    assert gt[0, 3] == 3                                              # the input is left as it was


def test_table1_velocity_follows_the_speaking_modes(result):
    # the tiny dataset's arms swing only while its "voice" is on: SS and LS must be faster than NS
    gt = result["ground_truth_velocity"]
    assert gt == result["systems"]["ground_truth"]["velocity"]
    assert min(gt["NS"]["frames"], gt["SS"]["frames"], gt["LS"]["frames"]) > 0
    assert gt["SS"]["mean"] > 3 * gt["NS"]["mean"] and gt["LS"]["mean"] > 3 * gt["NS"]["mean"]
    assert result["systems"]["ground_truth"]["speed_ratio"]["ratio"] > 2
    assert sum(v["frames"] for v in gt.values()) == result["frames"]


def test_every_system_and_field_is_there(result):
    assert TOP_FIELDS - {"command"} <= set(result)
    assert set(result["systems"]) == {"ground_truth", "unmatched", "mean_pose", "truth_at_mean_stance", "streaming_50ms",
                                      "streaming_50ms_no_prediction", "streaming_1000ms",
                                      "streaming_1000ms_no_prediction"}
    for name, r in result["systems"].items():
        assert SYSTEM_FIELDS <= set(r), name
        if r["kind"] == "model":
            assert r["diversity_cm"] > 0, name                        # two seeds, two motions
            assert r["diversity_upper_cm"] > 0, name                  # ... and two upper bodies
            assert r["seeds"] == 2 and r["lookahead_ms"] in (50, 1000)
            # per-clip FGD over each baseline's on the same clips: the ratio of the means, and an
            # interval over the clips that holds it
            vs = r["fgd_vs"]["fgd/mean_pose"]
            assert vs["ratio"] == pytest.approx(r["fgd"] / result["systems"]["mean_pose"]["fgd"], rel=1e-6)
            assert vs["interval95"][0] <= vs["ratio"] <= vs["interval95"][1], (name, vs)
        else:
            assert r["diversity_cm"] is None and r["diversity_upper_cm"] is None
    assert result["clips"] == ["clip01", "clip02"]
    assert result["extractor"]["trained_now"] and result["extractor"]["train_clips"] == 1
    # the tiny skeleton has none of the joints the corpus semantics measure reads: null, with the reason
    assert result["semantics"]["available"] is False and "skeleton" in result["semantics"]["note"]
    assert all(r["semantics_rate"] is None for r in result["systems"].values())
    assert result["keyword_spotter"] is None                         # the tiny checkpoint has none
    json.dumps(result, allow_nan=False)                               # standard JSON: no NaN anywhere


def test_next_word_prediction_changes_the_motion(eval_dataset, tiny_checkpoint):
    from bodyformer.model.pipeline import WordFeaturizer
    from bodyformer.model.speech.transcripts import read_transcript
    from bodyformer.model.speech.words import WordPCA
    from bodyformer.model.synth import load_model, read_audio, synth_streaming

    ckpt = load_model(tiny_checkpoint)
    audio = read_audio(eval_dataset / "wav" / "clip01.wav")
    words = read_transcript(eval_dataset / "tsv" / "clip01.tsv")
    inner, cache = WordFeaturizer(WordPCA.from_state(ckpt.pca)), {}
    with_pred = ev.stream_poses(ckpt, audio, words, 0, 1, ev.MemoFeaturizer(inner, cache, True))
    # the memoised featurizer gives exactly what synth --streaming gives
    np.testing.assert_allclose(with_pred, synth_streaming(ckpt, audio, words, 0, 1)[0], atol=1e-5)
    n_cached = len(cache)
    without = ev.stream_poses(ckpt, audio, words, 0, 1, ev.MemoFeaturizer(inner, cache, False))
    assert len(cache) == n_cached                                    # the second run embedded nothing
    assert np.abs(with_pred - without).max() > 1e-4


def test_ground_truth_goes_through_the_checkpoint_fk(eval_dataset, tiny_checkpoint):
    from bodyformer.model.motion.bvh import read_bvh
    from bodyformer.model.motion.resample import resample_clip
    from bodyformer.model.motion.skeleton import clip_from_bvh
    from bodyformer.model.pipeline import PoseDecoder
    from bodyformer.model.synth import load_model

    ckpt = load_model(tiny_checkpoint)
    bvh = eval_dataset / "bvh" / "clip01.bvh"
    poses = ev.ground_truth_poses(bvh, ckpt.skeleton)
    decoded = PoseDecoder(ckpt.skeleton).clip(poses).positions_m()
    raw = resample_clip(clip_from_bvh(read_bvh(bvh), units_m=0.01), 20).positions_m()
    assert decoded.shape == raw.shape
    # the same body up to where the hips stand (the pose vector's root is relative to its mean)
    np.testing.assert_allclose(decoded - decoded[:, :1], raw - raw[:, :1], atol=1e-4)
    assert len(ev.ground_truth_poses(bvh, ckpt.skeleton, 500)) == 500


def test_motion_windows_and_extractor_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    short = rng.standard_normal((10, 4, 3)).astype(np.float32)
    win = motion_windows(short)
    assert win.shape == (1, WINDOW_FRAMES, 12)
    np.testing.assert_array_equal(win[0, 10:], np.repeat(short[-1].reshape(1, -1), WINDOW_FRAMES - 10, 0))
    assert motion_windows(rng.standard_normal((100, 4, 3)), stride=4).shape[0] == (100 - WINDOW_FRAMES) // 4 + 1
    t = np.arange(200) / 20
    clip = np.stack([np.sin(2 * np.pi * t * (j + 1) / 3)[:, None] * np.ones(3) for j in range(4)], 1)
    ext = train_extractor([clip], "k", steps=20, progress=False)
    ext.save(tmp_path / "e.pt")
    back = load_extractor(tmp_path / "e.pt")
    assert back.key == "k" and back.info["steps"] == 20
    np.testing.assert_allclose(back.features(clip), ext.features(clip), atol=1e-6)
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    from bodyformer.model.errors import UserError
    with pytest.raises(UserError):
        load_extractor(tmp_path / "bad.pt")


def test_cli_json_and_table(result, eval_dataset, tiny_checkpoint, capsys):
    # the extractor trained by `result` is reused (same train split, same steps)
    r = run_cli("--checkpoint", tiny_checkpoint, "--data", eval_dataset, "--json", "--seeds", "2",
                "--jobs", "2", "--extractor-steps", STEPS)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert TOP_FIELDS <= set(out)
    assert out["command"].startswith("bodyformer eval --checkpoint")
    assert out["clips"] == ["clip01", "clip02"] and out["extractor"]["trained_now"] is False
    assert out["checkpoint"] == str(tiny_checkpoint) and out["data"] == str(eval_dataset)
    # two worker processes generate exactly what one process does
    for name, r in result["systems"].items():
        for key in ("fgd", "maje_cm", "diversity_cm", "beat_alignment"):
            want = r[key] if r[key] is None else pytest.approx(r[key], rel=1e-6, abs=1e-9)
            assert out["systems"][name][key] == want, (name, key)

    from bodyformer.realtime.cli import main
    assert main(["eval", "--checkpoint", str(tiny_checkpoint), "--data", str(eval_dataset), "--seeds", "1",
                 "--max-clips", "1", "--jobs", "1", "--extractor-steps", STEPS, "--lookahead-ms", "100"]) == 0
    table = capsys.readouterr().out
    row = next(ln.split() for ln in table.splitlines() if ln.startswith("streaming_100ms "))
    assert row[5] == "-" and float(row[4]) > 0                        # one seed: no diversity; MAJE > 0
    assert float(row[3]) > 0                                          # FGDup
    for name in ("ground_truth", "unmatched", "mean_pose", "streaming_100ms", "streaming_1000ms_no_prediction"):
        assert name in table
    assert "FGD" in table and "FGDup" in table and "MAJE cm" in table and "NS m/s" in table
    # --variety 0: every seed draws the prior's mean, so two seeds make one motion
    assert main(["eval", "--checkpoint", str(tiny_checkpoint), "--data", str(eval_dataset), "--seeds", "2",
                 "--max-clips", "1", "--jobs", "1", "--extractor-steps", STEPS, "--quick", "--variety", "0"]) == 0
    table = capsys.readouterr().out
    row = next(ln.split() for ln in table.splitlines() if ln.startswith("streaming_50ms "))
    assert "variety 0" in table.splitlines()[0] and float(row[5]) < 1e-3 and float(row[6]) < 1e-3, table
    assert result["systems"]["streaming_50ms"]["diversity_cm"] > 0.1    # the default differs


def test_errors_exit_2_with_one_line(eval_dataset, tiny_checkpoint, tmp_path, capsys):
    r = run_cli("--data", tmp_path / "missing")                      # before any model is loaded
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "does not exist" in r.stderr

    from bodyformer.realtime.cli import main
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage" * 10)
    for args in (["--data", eval_dataset, "--split", "validation"],
                 ["--data", eval_dataset, "--checkpoint", bad],
                 ["--data", eval_dataset, "--checkpoint", tiny_checkpoint, "--lookahead-ms", "70"],
                 ["--data", eval_dataset, "--checkpoint", tiny_checkpoint, "--offline-checkpoint", tiny_checkpoint],
                 ["--data", eval_dataset, "--checkpoint", tiny_checkpoint, "--seeds", "0"],
                 ["--data", eval_dataset, "--checkpoint", tiny_checkpoint, "--variety", "nan"]):
        assert main(["eval", *map(str, args)]) == 2, args
        err = capsys.readouterr().err.strip()
        assert err.startswith("bodyformer: error: ") and len(err.splitlines()) == 1, (args, err)


def test_offline_checkpoint_is_a_system(eval_dataset, tiny_checkpoint, tmp_path):
    import dataclasses

    from bodyformer.model.checkpoint import save_checkpoint
    from bodyformer.model.synth import load_model

    ckpt = load_model(tiny_checkpoint)
    # a stand-in for a paper-mask model: the same weights, saved with the offline (whole-clip) masks
    cfg = dataclasses.replace(ckpt.config, mask="offline")
    path = save_checkpoint(tmp_path / "offline.pt", ckpt.model, cfg, ckpt.stats, ckpt.pca, ckpt.skeleton,
                           lookahead_range=ckpt.lookahead_range)
    out = ev.evaluate(ckpt, eval_dataset, seeds=1, max_clips=1, offline_ckpt=load_model(path),
                      extractor_steps=int(STEPS), progress=False)
    off = out["systems"]["offline"]
    assert out["offline_checkpoint"] == str(path) and off["kind"] == "model"
    assert off["maje_cm"] > 0 and off["fgd"] > 0 and off["diversity_cm"] is None
    assert out["clips"] == ["clip01"]                                 # unmatched borrows clip00 from train
    assert out["systems"]["unmatched"]["maje_cm"] > 0
    assert "offline" in ev.format_table({"command": "x", **out})


def test_other_takes_are_found_in_take_order(tmp_path):
    (tmp_path / "takes").mkdir()
    for name in ("clip01.2.bvh", "clip01.10.bvh", "clip01.1.bvh", "clip010.1.bvh", "clip01.x.bvh"):
        (tmp_path / "takes" / name).write_text("")
    assert [p.name for p in ev.other_takes(tmp_path, "clip01")] == ["clip01.1.bvh", "clip01.2.bvh", "clip01.10.bvh"]
    assert ev.other_takes(tmp_path, "clip02") == [] and ev.other_takes(tmp_path / "none", "clip01") == []


def test_another_take_is_a_baseline_scored_take_by_take(eval_dataset, tiny_checkpoint, tmp_path):
    from bodyformer.model.synth import load_model

    ds = tmp_path / "ds"
    shutil.copytree(eval_dataset, ds, ignore=shutil.ignore_patterns("fgd-extractor*"))
    (ds / "takes").mkdir()
    # take 1 of each test clip is its own motion (scores as the ground truth), take 2 another clip's
    for name, other in (("clip01", "clip02"), ("clip02", "clip00")):
        shutil.copy(ds / "bvh" / f"{name}.bvh", ds / "takes" / f"{name}.1.bvh")
        shutil.copy(ds / "bvh" / f"{other}.bvh", ds / "takes" / f"{name}.2.bvh")
    out = ev.evaluate(load_model(tiny_checkpoint), ds, seeds=1, quick=True, extractor_steps=int(STEPS),
                      progress=False)
    s = out["systems"]
    take = s["another_take"]
    assert take["kind"] == "baseline" and take["seeds"] == 2
    assert take["diversity_cm"] > 0                                   # two takes, two motions
    assert 0 < take["maje_cm"] < s["unmatched"]["maje_cm"]            # half of it is the clip's own motion
    assert take["fgd"] > 0
    vs = s["streaming_50ms"]["fgd_vs"]["fgd/another_take"]
    assert vs["ratio"] == pytest.approx(s["streaming_50ms"]["fgd"] / take["fgd"], rel=1e-6)
    assert "another_take" in ev.format_table({"command": "x", **out})
    (ds / "takes" / "clip02.2.bvh").unlink()
    (ds / "takes" / "clip02.1.bvh").unlink()                          # a clip without takes: no row
    out = ev.evaluate(load_model(tiny_checkpoint), ds, seeds=1, quick=True, extractor_steps=int(STEPS),
                      progress=False)
    assert "another_take" not in out["systems"]


def test_the_upper_body_view_ignores_the_stance(tiny_checkpoint):
    """upper_body_in_hips_frame: turning the hips (the stance) and moving a leg leaves the upper
    body's feature unchanged; bending an arm changes it."""
    from bodyformer.model.checkpoint import load_checkpoint
    from bodyformer.model.motion.rotations import axis_angle_to_matrix
    from bodyformer.model.motion_features import upper_body_in_hips_frame
    from bodyformer.model.pipeline import PoseDecoder

    ckpt = load_checkpoint(tiny_checkpoint)
    dec = PoseDecoder(ckpt.skeleton)
    upper = ev.UpperBody(dec)
    assert upper.available
    clip = dec.clip(np.tile(np.asarray(ckpt.stats["pose_mean"], np.float32), (5, 1)))
    joint_of, parents = dec.retarget.joint_of, dec.skeleton.parents

    def view(c):
        return upper_body_in_hips_frame(c.positions_m(), c.local_rot, parents, upper.hips, upper.upper)

    base = view(clip)
    np.testing.assert_allclose(base, upper.positions(np.tile(np.asarray(ckpt.stats["pose_mean"], np.float32), (5, 1))))
    for bone, axis, angle in (("Hips", [0.0, 1.0, 0.3], 0.7), ("LeftUpperLeg", [1.0, 0.0, 0.0], 0.4)):
        j = joint_of[bone]
        clip.local_rot[:, j] = axis_angle_to_matrix(np.array(axis) / np.linalg.norm(axis), angle) @ clip.local_rot[:, j]
    np.testing.assert_allclose(view(clip), base, atol=1e-9)
    j = joint_of["LeftLowerArm"]
    clip.local_rot[:, j] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 1.0) @ clip.local_rot[:, j]
    assert np.abs(view(clip) - base).max() > 0.01


def test_the_keyword_spotter_rate_counts_the_lexicon_words_it_names(tiny_checkpoint):
    """A spotter that always names "wave" is right on exactly the wave words of a transcript."""
    import types

    import torch

    from bodyformer.model.speech.transcripts import Word
    from bodyformer.model.synth import load_model

    ckpt = load_model(tiny_checkpoint)
    model = ckpt.model
    classes = sorted(["bow", "call", "guide", "raise", "respond", "wave"])
    model.add_keyword_spotter(len(classes))
    with torch.no_grad():
        model.keyword_spotter.out.weight.zero_()
        model.keyword_spotter.out.bias.zero_()
        model.keyword_spotter.out.bias[1 + classes.index("wave")] = 5.0
    # "cat" starts where "hello" ends, inside its last frame: it is no lexicon word and must not count
    words = [Word("hello", 0.5, 0.91), Word("cat", 0.91, 1.2), Word("thanks", 1.5, 1.9), Word("look", 2.5, 2.8), Word("goodbye", 3.5, 4.0),
             Word("cat", 4.5, 4.8)]
    audio = np.random.default_rng(0).normal(0, 0.05, 16000 * 5).astype(np.float32)
    clip = types.SimpleNamespace(audio=audio, words=words)
    out = ev.keyword_spotter_rate(types.SimpleNamespace(model=model, stats=ckpt.stats), [clip])
    assert out["words"] == 4 and out["rate"] == pytest.approx(2 / 4) and out["chance"] == pytest.approx(1 / 6)


def test_the_fgd_of_a_clip_with_one_window_is_none_not_a_crash():
    """A clip under 1.9 s gives one feature window: no covariance, so no FGD (scipy's sqrtm raised)."""
    from bodyformer.model.evaluate import frechet

    rng = np.random.default_rng(0)
    many = rng.standard_normal((40, 8))
    assert frechet(many[:1], many) is None and frechet(many, many[:1]) is None
    assert frechet(many, many) == pytest.approx(0.0, abs=1e-6)
    assert frechet(many, many + 1.0) == pytest.approx(8.0, rel=1e-6)
