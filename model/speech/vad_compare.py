"""Voice activity for the speaking modes, compared on corpus audio: clean, noisy, reverberant.

    python -m bodyformer.model.speech.vad_compare --data corpus/bandai-espeak [--split test] [--json]
    python -m bodyformer.model.speech.vad_compare --data corpus/bandai-voices --mode-rules 6:0,6:20

Ground truth per clip: speech frames = the 20 fps frames that the transcript's word spans overlap
(``words.word_frame_span``); ground-truth modes = ``causal_modes`` of those frames, so the same 300 ms
hangover and 2 s long-speaking rule apply to truth and detector alike. For each detector and
condition (``augment.condition_spec``: pink or babble noise at 30, 10, 5 dB SNR, a 0.5 s RT60 room),
it reports the frame accuracy of speech/silence and of NS/SS/LS after ``causal_modes``, and the CPU
time per second of audio (``time.process_time``; the energy detector is timed from log-mel frames,
which the live path computes anyway, and with the mel included).

Detectors:
    energy       the previous rule, ``modes.EnergyVad`` (full-band level vs an adaptive floor, mel frames)
    subband      the project's ``modes.voice_activity`` now (sub-band SNR over a 2 s minimum floor)
    webrtc-N     webrtcvad (``webrtcvad-wheels``) at aggressiveness N on 10 ms frames; a 50 ms model
                 frame is voiced when at least ``WEBRTC_MIN_VOICED`` of its five 10 ms frames are
                 (causal: it sees only the samples up to the frame's end, like the mel frame)
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bodyformer.model.errors import UserError

SAMPLE_RATE_HZ = 16000
SAMPLES_PER_FRAME = 800
WEBRTC_SUBFRAME = 160          # 10 ms
WEBRTC_MIN_VOICED = 2          # of the 5 subframes of a 50 ms frame
DEFAULT_CONDITIONS = ("clean", "pink30", "pink10", "pink5", "babble30", "babble10", "babble5", "reverb")


# -- ground truth -----------------------------------------------------------------------------

def truth_speech(words, n_frames: int) -> np.ndarray:
    """(F,) bool: frames that a word's span overlaps."""
    from bodyformer.model.speech.words import word_frame_span

    out = np.zeros(int(n_frames), bool)
    for w in words:
        a, b = word_frame_span(w.start_s, w.end_s, n_frames)
        out[a:b] = True
    return out


def frame_scores(pred_vad: np.ndarray, true_speech: np.ndarray) -> dict:
    """Speech/silence and NS/SS/LS frame accuracy of a detector against the truth."""
    from bodyformer.model.speech.modes import causal_modes

    n = min(len(pred_vad), len(true_speech))
    pv, tv = np.asarray(pred_vad[:n], bool), np.asarray(true_speech[:n], bool)
    pm, _ = causal_modes(pv)
    tm, _ = causal_modes(tv)
    return {"frames": n, "speech_correct": int(np.sum(pv == tv)), "mode_correct": int(np.sum(pm == tm))}


# -- detectors --------------------------------------------------------------------------------

def subband_vad(log_mel_frames: np.ndarray) -> np.ndarray:
    """The project's detector (modes.voice_activity: sub-band SNR over a minimum-statistics floor)."""
    from bodyformer.model.speech.modes import voice_activity

    return np.asarray(voice_activity(log_mel_frames), bool)


def energy_vad(log_mel_frames: np.ndarray) -> np.ndarray:
    """The previous full-band energy rule (modes.EnergyVad)."""
    from bodyformer.model.speech.modes import EnergyVad

    return EnergyVad().push_frames(log_mel_frames)


def webrtc_available() -> bool:
    try:
        import webrtcvad  # noqa: F401
    except ImportError:
        return False
    return True


def webrtc_vad(audio: np.ndarray, aggressiveness: int = 2, min_voiced: int = WEBRTC_MIN_VOICED) -> np.ndarray:
    """(ceil(N/800),) bool from webrtcvad on 10 ms frames (see module docstring)."""
    import webrtcvad

    vad = webrtcvad.Vad(int(aggressiveness))
    x = np.asarray(audio, np.float64).reshape(-1)
    n_frames = -(-x.size // SAMPLES_PER_FRAME)
    pcm = (np.clip(np.pad(x, (0, n_frames * SAMPLES_PER_FRAME - x.size)), -1, 1) * 32767).astype("<i2").tobytes()
    step = WEBRTC_SUBFRAME * 2
    sub = np.array([vad.is_speech(pcm[i:i + step], SAMPLE_RATE_HZ) for i in range(0, len(pcm), step)], bool)
    return sub.reshape(n_frames, SAMPLES_PER_FRAME // WEBRTC_SUBFRAME).sum(axis=1) >= min_voiced


def detectors() -> dict:
    """name -> (input kind 'mel' or 'audio', function)."""
    out = {"energy (before)": ("mel", energy_vad), "subband (now)": ("mel", subband_vad)}
    if webrtc_available():
        for n in (0, 1, 2, 3):
            out[f"webrtc-{n}"] = ("audio", lambda a, n=n: webrtc_vad(a, n))
    return out


# -- conditions -------------------------------------------------------------------------------

def condition_audio(audio: np.ndarray, condition: str, seed: int, babble_sources) -> np.ndarray:
    from bodyformer.model import augment as A

    if condition == "clean":
        return np.asarray(audio, np.float32)
    if condition == "reverb":
        spec = A.condition_spec("reverb")
    elif condition.startswith(("pink", "babble", "white")):
        kind = condition.rstrip("0123456789")
        spec = A.AugmentSpec(noise=kind, snr_db=float(condition[len(kind):]))
    else:
        spec = A.condition_spec(condition)
    y, _ = A.augment(audio, [], spec, np.random.default_rng([int(seed), 5]), babble_sources)
    return y


# -- the comparison ---------------------------------------------------------------------------

def _clips(data: Path, split: str, max_clips: int | None):
    manifest_path = data / "manifest.json"
    if not manifest_path.is_file():
        raise UserError(f"{data}: no manifest.json; give a corpus made by `bodyformer corpus build`.")
    clips = [c["name"] for c in json.loads(manifest_path.read_text())["clips"] if c["split"] == split]
    if not clips:
        raise UserError(f"{data}: the manifest has no clips in the split {split!r}.")
    return clips[:max_clips] if max_clips else clips


def _conditioned_clips(data: Path, names: list[str], conditions, seed: int):
    """(clip name, condition, its audio under the condition, its transcript words) for every clip
    and condition; babble comes from the other clips, the degradation is seeded per clip."""
    from bodyformer.model.speech.audio import load_audio_16k
    from bodyformer.model.speech.transcripts import read_transcript

    audio = {n: load_audio_16k(data / "wav" / f"{n}.wav") for n in names}
    for ci, name in enumerate(names):
        words = read_transcript(data / "tsv" / f"{name}.tsv")
        others = [audio[m] for m in names if m != name] or [audio[name]]
        for cond in conditions:
            yield name, cond, condition_audio(audio[name], cond, seed * 1000 + ci, others), words


def compare(data: Path, split: str = "test", conditions=DEFAULT_CONDITIONS, max_clips: int | None = None,
            seed: int = 0) -> dict:
    from bodyformer.model.speech.mel import log_mel

    data = Path(data)
    names = _clips(data, split, max_clips)
    dets = detectors()
    total: dict = {}
    audio_s = 0.0
    for name, cond, x, words in _conditioned_clips(data, names, conditions, seed):
        t0 = time.process_time()
        mel = log_mel(x)
        mel_s = time.process_time() - t0
        truth = truth_speech(words, len(mel))
        if cond == "clean":
            audio_s += len(x) / SAMPLE_RATE_HZ
        for det, (kind, fn) in dets.items():
            t0 = time.process_time()
            vad = fn(mel if kind == "mel" else x)
            cost = time.process_time() - t0
            s = frame_scores(vad, truth)
            acc = total.setdefault(det, {}).setdefault(cond, {"frames": 0, "speech_correct": 0,
                                                              "mode_correct": 0, "cpu_s": 0.0, "mel_cpu_s": 0.0})
            for k in ("frames", "speech_correct", "mode_correct"):
                acc[k] += s[k]
            acc["cpu_s"] += cost
            acc["mel_cpu_s"] += mel_s if kind == "mel" else 0.0
    table = {}
    for det, conds in total.items():
        table[det] = {}
        for cond, a in conds.items():
            secs = a["frames"] / 20.0
            table[det][cond] = {"speech_acc": round(a["speech_correct"] / a["frames"], 4),
                                "mode_acc": round(a["mode_correct"] / a["frames"], 4),
                                "cpu_ms_per_s": round(1000 * a["cpu_s"] / secs, 3),
                                "cpu_ms_per_s_with_mel": round(1000 * (a["cpu_s"] + a["mel_cpu_s"]) / secs, 3)}
    return {"data": str(data), "split": split, "clips": len(names), "audio_s": round(audio_s, 1),
            "conditions": list(conditions), "detectors": table}


def mode_rule_sweep(data: Path, rules, split: str = "test", conditions=("clean", "pink10", "reverb", "telephone"),
                    max_clips: int | None = None, seed: int = 0) -> dict:
    """NS/SS/LS frame accuracy of the project's detector under other mode rules.

    ``rules``: (hangover_frames, turn_gap_frames) pairs for ``modes.causal_modes``; truth and detector
    go through the same rule. Accuracies are reported per speech engine of the corpus manifest."""
    from bodyformer.model.speech.mel import log_mel
    from bodyformer.model.speech.modes import causal_modes, voice_activity

    data = Path(data)
    names = _clips(data, split, max_clips)
    engine = {c["name"]: c.get("tts", "espeak") for c in json.loads((data / "manifest.json").read_text())["clips"]}
    heard: list = []
    for name, cond, x, words in _conditioned_clips(data, names, conditions, seed):
        vad = np.asarray(voice_activity(log_mel(x)), bool)
        truth = truth_speech(words, len(vad))
        n = min(len(vad), len(truth))
        heard.append((engine[name], cond, vad[:n], truth[:n]))
    table: dict = {}
    for hangover, gap in rules:
        row = table.setdefault(f"{hangover}:{gap}", {})
        for tts, cond, vad, truth in heard:
            pm, _ = causal_modes(vad, hangover, gap)
            tm, _ = causal_modes(truth, hangover, gap)
            acc = row.setdefault(f"{cond}/{tts}", [0, 0])
            acc[0] += int(np.sum(pm == tm))
            acc[1] += len(pm)
        for key, (ok, total) in row.items():
            row[key] = round(ok / total, 4)
    return {"data": str(data), "split": split, "clips": len(names), "rules": table}


def format_rule_table(result: dict) -> str:
    cols = list(next(iter(result["rules"].values())))
    lines = [f"NS/SS/LS frame accuracy, subband detector, {result['clips']} clips, split {result['split']}",
             "| hangover:turn gap (frames) | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for rule, row in result["rules"].items():
        lines.append(f"| {rule} | " + " | ".join(f"{100 * row[c]:.1f}" for c in cols) + " |")
    return "\n".join(lines)


def format_table(result: dict) -> str:
    conds = result["conditions"]
    lines = [f"NS/SS/LS frame accuracy (speech/silence accuracy), {result['clips']} clips, "
             f"{result['audio_s']:.0f} s per condition, split {result['split']}",
             "| detector | " + " | ".join(conds) + " | CPU ms per s of audio |",
             "|---|" + "---|" * len(conds) + "---|"]
    for det, row in result["detectors"].items():
        cells = [f"{100 * row[c]['mode_acc']:.1f} ({100 * row[c]['speech_acc']:.1f})" for c in conds]
        cost = row["clean"]["cpu_ms_per_s"] if "clean" in row else next(iter(row.values()))["cpu_ms_per_s"]
        with_mel = row.get("clean", {}).get("cpu_ms_per_s_with_mel", cost)
        cost_s = f"{cost:.2f}" + (f" ({with_mel:.1f} with the mel)" if with_mel != cost else "")
        lines.append(f"| {det} | " + " | ".join(cells) + f" | {cost_s} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--conditions", default=",".join(DEFAULT_CONDITIONS))
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--json", action="store_true")
    p.add_argument("--mode-rules", default=None, metavar="H:G,...",
                   help="instead: the subband detector's mode accuracy under these mode rules "
                        "(hangover:turn-gap frames, e.g. 6:0,6:20), per speech engine")
    args = p.parse_args(argv)
    conditions = [c for c in args.conditions.split(",") if c]
    try:
        if args.mode_rules:
            try:
                rules = [tuple(int(v) for v in r.split(":")) for r in args.mode_rules.split(",") if r]
                assert rules and all(len(r) == 2 and min(r) >= 0 for r in rules)
            except (ValueError, AssertionError):
                raise UserError("--mode-rules takes hangover:turn-gap pairs of frames, e.g. 6:0,6:20") from None
            if args.conditions == ",".join(DEFAULT_CONDITIONS):
                conditions = ["clean", "pink10", "reverb", "telephone"]
            result = mode_rule_sweep(args.data, rules, args.split, conditions, args.max_clips)
            print(json.dumps(result, indent=1) if args.json else format_rule_table(result))
            return 0
        result = compare(args.data, args.split, conditions, args.max_clips)
    except UserError as e:
        print(f"vad_compare: error: {e}")
        return 2
    print(json.dumps(result, indent=1) if args.json else format_table(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
