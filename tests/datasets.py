"""Small datasets that tests build themselves (no ../shared needed).

`make_tiny_dataset(root)` writes a GENEA-2022/23 layout dataset: WAVs of tone bursts with
pauses (so voice activity and all three speaking modes occur), BVHs of a small humanoid
skeleton whose arm swings while the "voice" is on, and TSV transcripts over the bursts.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bodyformer.model.motion.bvh import Bvh, BvhJoint, write_bvh
from bodyformer.model.speech.audio import write_wav
from bodyformer.model.speech.transcripts import Word, write_tsv

ROT = ["Zrotation", "Xrotation", "Yrotation"]
WORDS = "hello everyone look at this thank you so much goodbye".split()


def tiny_skeleton() -> list[BvhJoint]:
    # name, parent, offset (cm)
    spec = [("Hips", -1, (0, 95, 0)), ("Spine", 0, (0, 15, 0)), ("Chest", 1, (0, 15, 0)),
            ("Neck", 2, (0, 15, 0)), ("Head", 3, (0, 10, 0)),
            ("LeftUpperArm", 2, (18, 12, 0)), ("LeftLowerArm", 5, (28, 0, 0)), ("LeftHand", 6, (25, 0, 0)),
            ("RightUpperArm", 2, (-18, 12, 0)), ("RightLowerArm", 8, (-28, 0, 0)), ("RightHand", 9, (-25, 0, 0)),
            ("LeftUpperLeg", 0, (9, -5, 0)), ("LeftLowerLeg", 11, (0, -42, 0)), ("LeftFoot", 12, (0, -42, 0)),
            ("RightUpperLeg", 0, (-9, -5, 0)), ("RightLowerLeg", 14, (0, -42, 0)), ("RightFoot", 15, (0, -42, 0))]
    joints = []
    for name, parent, off in spec:
        channels = (["Xposition", "Yposition", "Zposition"] if parent < 0 else []) + ROT
        joints.append(BvhJoint(name=name, parent=parent, offset=np.array(off, float), channels=channels,
                               end_site=None))
    return joints


def speech_schedule(seed: int, duration_s: float):
    """[(start_s, end_s)] of voiced bursts: one short (<2 s) and one long (>2 s) segment."""
    rng = np.random.default_rng(seed)
    t, out = 0.6 + 0.2 * rng.random(), []
    for length in (1.2 + 0.3 * rng.random(), 3.0 + 0.5 * rng.random()):
        if t + length > duration_s - 0.5:
            break
        out.append((t, t + length))
        t += length + 1.0 + 0.3 * rng.random()
    return out


def make_clip(root: Path, name: str, seed: int, duration_s: float = 8.0) -> None:
    sr = 16000
    rng = np.random.default_rng(seed)
    n = int(duration_s * sr)
    audio = 0.001 * rng.standard_normal(n)
    words = []
    t_audio = np.arange(n) / sr
    segments = speech_schedule(seed, duration_s)
    wi = seed
    for s0, s1 in segments:
        on = (t_audio >= s0) & (t_audio < s1)
        f0 = 140 + 40 * np.sin(2 * np.pi * 3 * t_audio[on])
        syll = 0.5 + 0.5 * np.sin(2 * np.pi * 4 * t_audio[on]) ** 2
        audio[on] += 0.3 * syll * np.sin(2 * np.pi * np.cumsum(f0) / sr)
        k = s0
        while k + 0.35 <= s1:
            words.append(Word(WORDS[wi % len(WORDS)], k, k + 0.3))
            wi += 1
            k += 0.4
    write_wav(root / "wav" / f"{name}.wav", audio.astype(np.float32), sr)
    write_tsv(root / "tsv" / f"{name}.tsv", words)

    fps = 30
    frames = int(duration_s * fps)
    joints = tiny_skeleton()
    n_ch = sum(len(j.channels) for j in joints)
    motion = np.zeros((frames, n_ch))
    t = np.arange(frames) / fps
    active = np.zeros(frames)
    for s0, s1 in segments:
        active[(t >= s0) & (t < s1)] = 1.0
    col = 0
    for j in joints:
        if "Xposition" in j.channels:
            motion[:, col:col + 3] = j.offset
            col += 3
        if j.name == "LeftUpperArm":
            motion[:, col] = -70 + 25 * active * np.sin(2 * np.pi * 1.5 * t)   # Z: arm down/up
        if j.name == "RightUpperArm":
            motion[:, col] = 70 - 20 * active * np.sin(2 * np.pi * 1.2 * t + 1)
        if j.name == "Hips":
            motion[:, col + 2] = 3 * np.sin(2 * np.pi * 0.3 * t)               # a slow sway
        if j.name == "Head":
            motion[:, col + 1] = 5 * active * np.sin(2 * np.pi * 2 * t)
        col += 3
    write_bvh(root / "bvh" / f"{name}.bvh", Bvh(joints=joints, frame_time_s=1 / fps, motion=motion))


def make_tiny_dataset(root: Path, n_clips: int = 3, duration_s: float = 8.0) -> Path:
    root = Path(root)
    for sub in ("wav", "bvh", "tsv"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for i in range(n_clips):
        make_clip(root, f"clip{i:02d}", seed=i, duration_s=duration_s)
    return root


def write_corpus_manifest(folder: Path, seed: int = 1) -> Path:
    """A corpus folder with only the manifest fields `corpus keywords` reads (training voices and
    text per split), as `corpus build` writes them for `seed`; no clips."""
    import json

    from bodyformer.model.corpus import texts
    from bodyformer.model.corpus.build import voice_splits

    folder.mkdir(parents=True, exist_ok=True)
    text = {s: {"short": t.short, "clauses": t.clauses} for s, t in texts.split_texts(seed).items()}
    manifest = {"format": "bodyformer-corpus", "version": 2, "seed": seed, "voices": voice_splits(seed),
                "text": text, "clips": []}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder
