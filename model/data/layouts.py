"""Dataset layouts: a dataset is a folder of clips, each a WAV + a BVH + a transcript.

Two layouts are recognised, detected from the folder names:

    GENEA-2022/23           GENEA-2020 / Trinity
    DATASET/wav/NAME.wav    DATASET/Audio/NAME.wav
    DATASET/bvh/NAME.bvh    DATASET/Motion/NAME.bvh
    DATASET/tsv/NAME.tsv    DATASET/Transcripts/NAME.json (or .tsv)

A clip is the set of files sharing a stem. A clip without a transcript is kept (its
words are then empty); a clip without motion or audio is skipped and counted.
The GENEA-2023 naming `NAME_main-agent.*` is read as clip `NAME_main-agent`.
An optional `manifest.json` (written by `bodyformer corpus build`) gives each clip's
split; without it every clip is "train". Where its "clips" list exists, a clip it does not list
is not one of the dataset's (e.g. left by an earlier build into the same folder) and is skipped.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from bodyformer.model.errors import UserError

LAYOUTS = {
    "genea2022": {"audio": "wav", "motion": "bvh", "text": "tsv"},
    "trinity": {"audio": "Audio", "motion": "Motion", "text": "Transcripts"},
}
TRANSCRIPT_SUFFIXES = (".tsv", ".json", ".txt")


@dataclass(frozen=True)
class ClipFiles:
    name: str
    wav: Path
    bvh: Path
    transcript: Path | None
    split: str = "train"


def detect_layout(dataset: Path) -> str:
    """Name of the layout of `dataset` ("genea2022" or "trinity")."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise UserError(f"dataset folder {dataset} does not exist; give a folder with wav/ bvh/ tsv/ "
                        "(GENEA 2022/23) or Audio/ Motion/ Transcripts/ (Trinity)")
    for name, dirs in LAYOUTS.items():
        if (dataset / dirs["audio"]).is_dir() and (dataset / dirs["motion"]).is_dir():
            return name
    raise UserError(f"{dataset} is not a dataset: expected wav/ and bvh/ (GENEA 2022/23) "
                    "or Audio/ and Motion/ (Trinity) inside it")


def _read_splits(dataset: Path) -> dict[str, str] | None:
    """Clip name -> split from manifest.json; None where there is no manifest listing clips."""
    manifest = dataset / "manifest.json"
    if not manifest.is_file():
        return None
    try:
        data = json.loads(manifest.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{manifest} is not valid JSON ({exc}); rebuild the corpus or remove it") from None
    clips = data.get("clips") if isinstance(data, dict) else None
    if not isinstance(clips, list):
        return None
    return {c["name"]: c.get("split", "train") for c in clips if isinstance(c, dict) and "name" in c}


def list_clips(dataset: Path, split: str | None = None) -> list[ClipFiles]:
    """The clips of `dataset`, sorted by name; only those of `split` when given."""
    dataset = Path(dataset)
    dirs = LAYOUTS[detect_layout(dataset)]
    splits = _read_splits(dataset)
    clips = []
    unlisted = 0
    for wav in sorted((dataset / dirs["audio"]).glob("*.wav")):
        stem = wav.stem
        bvh = dataset / dirs["motion"] / f"{stem}.bvh"
        if not bvh.is_file():
            continue
        if splits is not None and stem not in splits:
            unlisted += 1
            continue
        transcript = None
        for suffix in TRANSCRIPT_SUFFIXES:
            candidate = dataset / dirs["text"] / f"{stem}{suffix}"
            if candidate.is_file():
                transcript = candidate
                break
        clip = ClipFiles(stem, wav, bvh, transcript, splits[stem] if splits is not None else "train")
        if split is None or clip.split == split:
            clips.append(clip)
    if not clips:
        which = f" in split '{split}'" if split else ""
        skipped = f", besides {unlisted} that its manifest.json does not list" if unlisted else ""
        raise UserError(f"dataset {dataset} has no clips{which} (a clip is a WAV and a BVH with the same name"
                        f"{skipped})")
    return clips
