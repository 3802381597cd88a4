"""Real motion capture for the corpus: the Bandai Namco gesture clips at 20 fps, as quaternions.

Conventions of this module (the corpus builder's internal view of motion):

- A clip is loaded from a BVH file with the same hierarchy as every other file of the set (Bandai
  Namco: ``joint_Root`` above ``Hips``, 6 channels on every joint, Euler ``Zrotation Xrotation
  Yrotation``, centimetres, Y up, 30 fps). BVH Euler channels are intrinsic in the listed order
  (``ZXY`` means R = Rz @ Rx @ Ry), as docs/ARCHITECTURE.md says.
- Inside the builder, motion is ``quats (F, J, 4)``: local joint rotations as unit quaternions
  ``(x, y, z, w)`` (scipy's order, the project's order), plus ``hips_cm (F, 3)``: the Hips position
  channels in the file's units. Frames are at ``FPS`` = 20 (resampled with slerp).
- The heading of each clip is normalised: its mean facing direction is turned so that the character's
  left points along +X (it faces +Z), and its mean horizontal Hips position is moved to x = z = 0.
- Non-root joints keep the constant values of their position channels (they equal the offsets); the
  writer puts them back unchanged, so an output file has exactly the source hierarchy and channels.

Reading and writing BVH here is deliberately small (this set's files only); the general reader lives
in ``bodyformer.model.motion.bvh``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from bodyformer.model.errors import FormatError, UserError

FPS = 20

# Upper-body joints: gesture units drive these; the rest (Hips, legs) hold the stance.
UPPER_JOINTS = ("Spine", "Chest", "Neck", "Head", "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L",
                "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R")
# Joints whose speed measures how much a gesture moves (m/s, summed).
ACTIVITY_JOINTS = ("Head", "LowerArm_L", "Hand_L", "LowerArm_R", "Hand_R")
NAMED_JOINTS = ("UpperLeg_L", "UpperLeg_R", *ACTIVITY_JOINTS)   # the joints the builder looks up by name


@dataclass
class Skeleton:
    """The hierarchy shared by every clip, and the verbatim header to write it back."""

    names: list[str]
    parents: list[int]
    offsets_cm: np.ndarray            # (J, 3) position-channel values (== offsets) per joint
    channels: list[list[str]]         # per joint, e.g. ["Xposition", ..., "Yrotation"]
    header: str                       # everything from HIERARCHY up to (not including) MOTION
    root_joint: int                   # the joint whose position channels move (Hips)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def upper_mask(self) -> np.ndarray:
        return np.array([n in UPPER_JOINTS for n in self.names])


@dataclass
class MocapClip:
    name: str
    content: str                      # e.g. "wave-left-hand", "bow"
    style: str
    quats: np.ndarray                 # (F, J, 4) local rotations at 20 fps, heading-normalised
    hips_cm: np.ndarray               # (F, 3) Hips position channels, centred horizontally
    extra: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return self.quats.shape[0]


def _euler_order(channels: list[str]) -> str:
    rot = [c[0].upper() for c in channels if c.lower().endswith("rotation")]
    return "".join(rot)


def parse_bvh(path: Path) -> tuple[Skeleton, float, np.ndarray]:
    """Parse a BVH file: (skeleton, frame time in s, motion (F, C) in file units)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UserError(f"{path}: cannot read the BVH file ({exc.strerror}).") from None
    except UnicodeDecodeError as exc:
        raise FormatError(path, f"not UTF-8 text (byte {exc.start}); is this a BVH file?",
                          _line_of_byte(path, exc.start)) from None
    lines = text.splitlines()
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    pending = -1
    in_end = False
    i = 0
    for i, raw in enumerate(lines):
        tok = raw.split()
        if not tok:
            continue
        key = tok[0]
        if key in ("ROOT", "JOINT", "OFFSET", "CHANNELS") and not _hierarchy_line_ok(tok, stack, len(names)):
            raise FormatError(path, f"bad {key} line {raw.strip()!r} in the hierarchy.", i + 1)
        if key in ("ROOT", "JOINT"):
            names.append(tok[1])
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending = len(names) - 1
        elif key == "End":
            in_end = True
            pending = -2
        elif key == "{":
            stack.append(pending if pending >= 0 else -2)
        elif key == "}":
            if not stack:
                raise FormatError(path, "unbalanced braces in the hierarchy.", i + 1)
            top = stack.pop()
            if top == -2:
                in_end = False
            pending = -1
        elif key == "OFFSET" and not in_end:
            offsets[stack[-1]] = [float(v) for v in tok[1:4]]
        elif key == "CHANNELS":
            channels[stack[-1]] = tok[2:2 + int(tok[1])]
        elif key == "MOTION":
            break
    else:
        raise FormatError(path, "no MOTION section; is this a BVH file?")
    header = "\n".join(lines[:i]) + "\n"
    try:
        n_frames = int(lines[i + 1].split(":")[1])
        frame_time_s = float(lines[i + 2].split(":")[1])
    except (IndexError, ValueError):
        raise FormatError(path, "bad Frames / Frame Time lines after MOTION.", i + 2) from None
    if n_frames < 1:
        raise FormatError(path, f"Frames: {n_frames}; a mocap clip needs at least one frame.", i + 2)
    if not 0.0 < frame_time_s < math.inf:
        raise FormatError(path, f"Frame Time: {frame_time_s:g}; it must be a positive number of seconds.", i + 3)
    n_ch = sum(len(c) for c in channels)
    values = _motion_values(path, lines, i + 3, n_frames)
    if values.size != n_frames * n_ch:
        raise FormatError(path, f"expected {n_frames} frames of {n_ch} channels; the file is truncated.",
                          i + 3 + min(n_frames, len(lines) - i - 3))
    motion = values.reshape(n_frames, n_ch)
    # The moving root is the first joint whose position channels vary (Bandai: Hips under joint_Root).
    skel = Skeleton(names, parents, np.array(offsets), channels, header, root_joint=0)
    return skel, frame_time_s, motion


def _line_of_byte(path: Path, offset: int) -> int:
    """The 1-based line of byte `offset` in the file."""
    return path.read_bytes()[:offset].count(b"\n") + 1


def _hierarchy_line_ok(tok: list[str], stack: list[int], n_joints: int) -> bool:
    """Whether a ROOT/JOINT, OFFSET or CHANNELS line can be read (numbers where numbers belong)."""
    if tok[0] in ("ROOT", "JOINT"):
        return len(tok) >= 2
    try:
        if tok[0] == "OFFSET":
            return len(tok) >= 4 and bool(stack) and all(math.isfinite(float(v)) for v in tok[1:4])
        return 0 <= int(tok[1]) <= len(tok) - 2 and bool(stack) and 0 <= stack[-1] < n_joints
    except (ValueError, IndexError):
        return False


def _motion_values(path: Path, lines: list[str], start: int, n_frames: int) -> np.ndarray:
    """The numbers of the `n_frames` motion lines from line index `start`, all finite."""
    try:
        values = np.array("\n".join(lines[start:start + n_frames]).split(), dtype=np.float64)
    except ValueError:
        values = None
    if values is None or not np.isfinite(values).all():
        for k, raw in enumerate(lines[start:start + n_frames]):
            for v in raw.split():
                try:
                    ok = math.isfinite(float(v))
                except ValueError:
                    ok = False
                if not ok:
                    raise FormatError(path, f"motion value {v!r} is not a finite number.", start + k + 1)
    return values


def _channel_columns(skel: Skeleton) -> list[tuple[list[int], list[int]]]:
    """Per joint: (column indices of position channels X,Y,Z, of rotation channels in file order)."""
    cols = []
    start = 0
    for ch in skel.channels:
        pos = [start + k for k, c in enumerate(ch) if c.lower().endswith("position")]
        rot = [start + k for k, c in enumerate(ch) if c.lower().endswith("rotation")]
        cols.append((pos, rot))
        start += len(ch)
    return cols


def motion_to_quats(skel: Skeleton, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """File motion -> (quats (F, J, 4), positions (F, J, 3) in file units from position channels)."""
    F = motion.shape[0]
    J = len(skel.names)
    quats = np.zeros((F, J, 4))
    quats[..., 3] = 1.0
    pos = np.tile(skel.offsets_cm, (F, 1, 1))
    for j, (pc, rc) in enumerate(_channel_columns(skel)):
        if rc:
            order = _euler_order(skel.channels[j])
            quats[:, j] = Rotation.from_euler(order, motion[:, rc], degrees=True).as_quat()
        if len(pc) == 3:
            pos[:, j] = motion[:, pc]
    return quats, pos, np.asarray(pos[0])


def quats_to_motion(skel: Skeleton, quats: np.ndarray, hips_cm: np.ndarray) -> np.ndarray:
    """(F, J, 4) local rotations + Hips positions -> file motion (F, C), other positions constant."""
    F = quats.shape[0]
    cols = _channel_columns(skel)
    n_ch = sum(len(c) for c in skel.channels)
    motion = np.zeros((F, n_ch))
    for j, (pc, rc) in enumerate(cols):
        if len(pc) == 3:
            motion[:, pc] = hips_cm if j == skel.root_joint else skel.offsets_cm[j]
        if rc:
            order = _euler_order(skel.channels[j])
            motion[:, rc] = Rotation.from_quat(quats[:, j].reshape(-1, 4)).as_euler(order, degrees=True)
    return motion


def format_bvh(skel: Skeleton, motion: np.ndarray, fps: int = FPS) -> str:
    """The BVH text for a motion (values with 4 decimals, so equal inputs give equal bytes)."""
    rows = "\n".join(" ".join(f"{v:.4f}" for v in row) for row in np.where(np.abs(motion) < 5e-5, 0.0, motion))
    return (f"{skel.header}MOTION\nFrames: {motion.shape[0]}\nFrame Time: {1.0 / fps:.6f}\n"
            f"{rows}\n")


def resample_quats(quats: np.ndarray, pos: np.ndarray, fps_from: float, fps_to: float = FPS):
    """Resample (F, J, 4) rotations by slerp and (F, 3) positions linearly to another rate."""
    F = quats.shape[0]
    duration = (F - 1) / fps_from
    n_out = int(math.floor(duration * fps_to + 1e-9)) + 1
    t = np.arange(n_out) * fps_from / fps_to           # in source frames
    i0 = np.clip(np.floor(t).astype(int), 0, F - 1)
    i1 = np.clip(i0 + 1, 0, F - 1)
    a = (t - i0)[:, None]
    out_q = slerp(quats[i0], quats[i1], a)
    out_p = pos[i0] * (1 - a) + pos[i1] * a
    return out_q, out_p


def slerp(q0: np.ndarray, q1: np.ndarray, w) -> np.ndarray:
    """Spherical interpolation of unit quaternions (..., 4) with weight w (broadcast over joints)."""
    w = np.asarray(w, dtype=np.float64)
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0)[..., None], -q1, q1)
    dot = np.abs(dot).clip(-1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-6
    safe = np.where(small, 1.0, sin)
    if w.ndim < dot.ndim:
        w = w.reshape(w.shape + (1,) * (dot.ndim - w.ndim))
    w = np.broadcast_to(w, dot.shape)
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / safe)
    b = np.where(small, w, np.sin(w * theta) / safe)
    out = a[..., None] * q0 + b[..., None] * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def forward_positions_m(skel: Skeleton, quats: np.ndarray, hips_cm: np.ndarray) -> np.ndarray:
    """World joint positions (F, J, 3) in metres (root joint's own channels taken as identity)."""
    F, J = quats.shape[:2]
    rots = Rotation.from_quat(quats.reshape(-1, 4)).as_matrix().reshape(F, J, 3, 3)
    world_r = np.zeros_like(rots)
    world_p = np.zeros((F, J, 3))
    for j in range(J):
        p = skel.parents[j]
        if p < 0:
            world_r[:, j] = rots[:, j]
            world_p[:, j] = skel.offsets_cm[j]
            continue
        off = hips_cm if j == skel.root_joint else skel.offsets_cm[j]
        world_r[:, j] = world_r[:, p] @ rots[:, j]
        world_p[:, j] = world_p[:, p] + np.einsum("fab,fb->fa", world_r[:, p], np.broadcast_to(off, (F, 3)))
    return world_p * 0.01


def activity_speed(skel: Skeleton, quats: np.ndarray, hips_cm: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Per-frame gesture activity (F,): summed speed of head, forearms and hands in m/s, smoothed."""
    pos = forward_positions_m(skel, quats, hips_cm)
    idx = [skel.index(n) for n in ACTIVITY_JOINTS]
    p = pos[:, idx]
    v = np.zeros(p.shape[0])
    if p.shape[0] > 1:
        step = np.linalg.norm(np.diff(p, axis=0), axis=-1).sum(axis=1) * fps
        v[1:] = step
        v[0] = step[0]
    k = np.array([1, 2, 3, 2, 1], dtype=np.float64)
    k /= k.sum()
    return np.convolve(np.pad(v, 2, mode="edge"), k, mode="valid")


def _heading_rad(skel: Skeleton, quats: np.ndarray) -> float:
    """Mean yaw (about +Y) of the hips' left-right axis, measured from +X."""
    hips = skel.root_joint
    left, right = skel.index("UpperLeg_L"), skel.index("UpperLeg_R")
    lateral_local = skel.offsets_cm[left] - skel.offsets_cm[right]
    r = Rotation.from_quat(quats[:, skel.parents[hips]]) * Rotation.from_quat(quats[:, hips]) \
        if skel.parents[hips] >= 0 else Rotation.from_quat(quats[:, hips])
    lat = r.apply(lateral_local)
    mean = lat.mean(axis=0)
    # yaw such that Ry(yaw) @ (+X) points along the lateral axis: x = cos, z = -sin.
    return math.atan2(-mean[2], mean[0])


def normalise_heading(skel: Skeleton, quats: np.ndarray, hips_cm: np.ndarray):
    """Turn a clip so that its mean left points along +X, and centre its Hips horizontally."""
    yaw = _heading_rad(skel, quats)
    turn = Rotation.from_euler("y", -yaw)
    q = quats.copy()
    hips = skel.root_joint
    q[:, hips] = (turn * Rotation.from_quat(quats[:, hips])).as_quat()
    p = turn.apply(hips_cm)
    p[:, [0, 2]] -= p[:, [0, 2]].mean(axis=0)
    return q, p


def load_clip(path: Path, skel_ref: Skeleton | None = None) -> tuple[Skeleton, MocapClip]:
    skel, frame_time_s, motion = parse_bvh(path)
    if skel_ref is not None and skel.names != skel_ref.names:
        raise FormatError(path, "its skeleton differs from the other mocap files; use one skeleton.")
    missing = [n for n in NAMED_JOINTS if n not in skel.names]
    if missing:
        raise FormatError(path, f"its skeleton lacks the joints {', '.join(missing)} of the Bandai Namco one.")
    skel.root_joint = skel.index("Hips") if "Hips" in skel.names else 0
    quats, pos, _ = motion_to_quats(skel, motion)
    hips = pos[:, skel.root_joint]
    q20, h20 = resample_quats(quats, hips, 1.0 / frame_time_s, FPS)
    # The top root's own channels are constant (Bandai: zero); hold them at identity.
    if skel.parents[skel.root_joint] >= 0:
        q20[:, skel.parents[skel.root_joint]] = [0.0, 0.0, 0.0, 1.0]
    q20, h20 = normalise_heading(skel, q20, h20)
    content, style = _labels(path)
    return skel, MocapClip(path.stem, content, style, q20, h20)


def _labels(path: Path) -> tuple[str, str]:
    """Content and style from the file name ``dataset-N_CONTENT_STYLE_NNN.bvh``."""
    parts = path.stem.split("_")
    if len(parts) >= 3:
        return parts[1], parts[2]
    meta = path.with_suffix(".json")
    if meta.exists():
        try:
            d = json.loads(meta.read_text(encoding="utf-8"))
        except OSError as exc:
            raise UserError(f"{meta}: cannot read the clip's labels ({exc.strerror}).") from None
        except UnicodeDecodeError as exc:
            raise FormatError(meta, f"not UTF-8 text (byte {exc.start}).", _line_of_byte(meta, exc.start)) from None
        except json.JSONDecodeError as exc:
            raise FormatError(meta, f"not valid JSON ({exc.msg}).", exc.lineno) from None
        if not isinstance(d, dict):
            raise FormatError(meta, "not a JSON object with the clip's content and style.")
        return str(d.get("content", "unknown")), str(d.get("style", "unknown"))
    return "unknown", "unknown"


def find_mocap_files(mocap_dir: Path) -> list[Path]:
    mocap_dir = Path(mocap_dir)
    if not mocap_dir.is_dir():
        raise UserError(f"{mocap_dir}: no such mocap folder; give the folder holding the .bvh files.")
    files = sorted(mocap_dir.rglob("*.bvh"))
    if not files:
        raise UserError(f"{mocap_dir}: no .bvh files in it; give the folder holding the mocap BVH files.")
    return files


def spread_evenly(files: list[Path], n: int) -> list[Path]:
    """n files spread over the sorted list (so a small selection still covers every content)."""
    if n >= len(files):
        return files
    by_content: dict[str, list[Path]] = {}
    for f in files:
        by_content.setdefault(_labels(f)[0], []).append(f)
    chosen: list[Path] = []
    k = 0
    while len(chosen) < n:
        for content in sorted(by_content):
            lst = by_content[content]
            if k < len(lst) and len(chosen) < n:
                chosen.append(lst[k])
        k += 1
    return sorted(chosen)
