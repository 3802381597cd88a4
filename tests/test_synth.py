"""`bodyformer synth` end to end on a small trained checkpoint."""
import subprocess
import sys
from pathlib import Path

import numpy as np

from bodyformer.model.motion.bvh import read_bvh
from bodyformer.model.speech.audio import read_wav

BIN = Path(sys.executable).parent / "bodyformer"


def synth(*args):
    return subprocess.run([str(BIN), "synth", *map(str, args)], capture_output=True, text=True, timeout=300)


def test_synth_bvh_length_seed_and_variation(tiny_dataset, tiny_checkpoint, tmp_path):
    wav = tiny_dataset / "wav" / "clip01.wav"
    tsv = tiny_dataset / "tsv" / "clip01.tsv"
    audio, sr = read_wav(wav)
    outs = {}
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        out = tmp_path / f"{name}.bvh"
        r = synth(wav, "--transcript", tsv, "--checkpoint", tiny_checkpoint, "--seed", seed, "-o", out)
        assert r.returncode == 0, r.stderr
        outs[name] = read_bvh(out)
    frames = outs["a"].motion.shape[0]
    assert abs(frames - len(audio) / sr * 20) <= 1
    assert abs(outs["a"].fps - 20) < 1e-6
    np.testing.assert_allclose(outs["a"].motion, outs["b"].motion, atol=1e-4)   # same seed, same motion
    assert np.abs(outs["a"].motion - outs["c"].motion).max() > 1e-3             # another seed, another


def test_synth_errors_are_one_sentence(tiny_checkpoint, tmp_path):
    short = tmp_path / "short.wav"
    from bodyformer.model.speech.audio import write_wav
    write_wav(short, np.zeros(400, np.float32), 16000)
    notwav = tmp_path / "x.wav"
    notwav.write_text("hello")
    bad_ckpt = tmp_path / "bad.pt"
    bad_ckpt.write_bytes(b"\x00garbage" * 10)
    for args in ([short, "--checkpoint", tiny_checkpoint, "-o", tmp_path / "o.bvh"],
                 [notwav, "--checkpoint", tiny_checkpoint, "-o", tmp_path / "o.bvh"],
                 [tmp_path / "missing.wav", "--checkpoint", tiny_checkpoint, "-o", tmp_path / "o.bvh"],
                 [short, "--checkpoint", bad_ckpt, "-o", tmp_path / "o.bvh"],
                 [short, "--checkpoint", tiny_checkpoint, "-o", tmp_path / "o.bvh", "--variety", "-0.5"]):
        r = synth(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_synth_offline_with_a_streaming_checkpoint_says_how_to_get_an_offline_one(tiny_dataset, tiny_checkpoint,
                                                                                   tmp_path):
    r = synth(tiny_dataset / "wav" / "clip01.wav", "--offline", "--checkpoint", tiny_checkpoint,
              "-o", tmp_path / "o.bvh")
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "make offline-model" in r.stderr, r.stderr
    assert not (tmp_path / "o.bvh").exists()
