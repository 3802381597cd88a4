"""VMC output: we are the Performer, sending OSC over UDP to a Marionette (DESIGN "Wire formats").

Per output frame, in this order:

- ``/VMC/Ext/Root/Pos`` (s "root", f px py pz, f qx qy qz qw): the avatar root; its position is the
  pose's root translation, its rotation the identity (the Hips rotation travels as a bone).
- ``/VMC/Ext/Bone/Pos`` per mapped bone (s exact HumanBodyBones PascalCase name, f local position
  xyz, f local quaternion xyzw). Positions are the humanoid's rest offsets given by the caller
  (receivers apply them; zeros would collapse the avatar). Unmapped bones (fingers) are not sent.
- ``/VMC/Ext/OK`` (i 1) and exactly one ``/VMC/Ext/T`` (f seconds), last.

Conventions: our humanoid is right-handed, Y up, +Z facing; Unity is left-handed, Y up, +Z forward.
``to_unity_position``: (x, y, z) -> (-x, y, z); ``to_unity_quaternion``: (x, y, z, w) -> (x, -y, -z, w).
Every number is cast with ``float()`` / ``int()`` before encoding (receivers skip a message with an
int where a float belongs).

Datagrams: with bundles (the default) messages are packed greedily into bundles of at most
``target_datagram_bytes`` (1,200, about 13 bones a bundle, as the reference sender does) and never
more than ``MAX_DATAGRAM_BYTES`` = 1,472 (an Ethernet MTU minus IP and UDP headers); the OK and T
messages travel in the last bundle. ``bundle=False`` sends one message per datagram, for receivers
that cannot take bundles. The OSC encoding is this module's own (a few lines: OSC 1.0 strings,
int32, float32, bundles with the "immediately" timetag); the tests decode it with python-osc.
"""
from __future__ import annotations

import functools
import socket
import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from bodyformer.model.errors import UserError

DEFAULT_VMC_HOST = "127.0.0.1"
DEFAULT_VMC_PORT = 39539
MAX_DATAGRAM_BYTES = 1472
TARGET_DATAGRAM_BYTES = 1200

# Unity's HumanBodyBones, in Unity's enum order (finger bones included, for name checking).
HUMAN_BODY_BONES = (
    "Hips", "LeftUpperLeg", "RightUpperLeg", "LeftLowerLeg", "RightLowerLeg", "LeftFoot", "RightFoot",
    "Spine", "Chest", "Neck", "Head", "LeftShoulder", "RightShoulder", "LeftUpperArm", "RightUpperArm",
    "LeftLowerArm", "RightLowerArm", "LeftHand", "RightHand", "LeftToes", "RightToes", "LeftEye",
    "RightEye", "Jaw",
    *[f"{side}{finger}{part}" for side in ("Left", "Right")
      for finger in ("Thumb", "Index", "Middle", "Ring", "Little")
      for part in ("Proximal", "Intermediate", "Distal")],
    "UpperChest",
)

# Rest offsets (metres, our right-handed Y-up +Z-facing frame, each bone relative to its parent)
# of a generic 1.7 m humanoid in T-pose: a fallback for callers without the avatar's own.
GENERIC_REST_OFFSETS_M = {
    "Hips": (0.0, 0.95, 0.0),
    "Spine": (0.0, 0.10, 0.0), "Chest": (0.0, 0.12, 0.0), "UpperChest": (0.0, 0.12, 0.0),
    "Neck": (0.0, 0.12, 0.0), "Head": (0.0, 0.09, 0.0),
    "LeftShoulder": (0.03, 0.08, 0.0), "RightShoulder": (-0.03, 0.08, 0.0),
    "LeftUpperArm": (0.12, 0.0, 0.0), "RightUpperArm": (-0.12, 0.0, 0.0),
    "LeftLowerArm": (0.27, 0.0, 0.0), "RightLowerArm": (-0.27, 0.0, 0.0),
    "LeftHand": (0.25, 0.0, 0.0), "RightHand": (-0.25, 0.0, 0.0),
    "LeftUpperLeg": (0.09, -0.05, 0.0), "RightUpperLeg": (-0.09, -0.05, 0.0),
    "LeftLowerLeg": (0.0, -0.42, 0.0), "RightLowerLeg": (0.0, -0.42, 0.0),
    "LeftFoot": (0.0, -0.40, 0.0), "RightFoot": (0.0, -0.40, 0.0),
    "LeftToes": (0.0, -0.06, 0.12), "RightToes": (0.0, -0.06, 0.12),
}


# -- conventions ---------------------------------------------------------------------------------
def to_unity_position(p) -> np.ndarray:
    """Right-handed (x, y, z) -> Unity left-handed (-x, y, z); batched over leading dims."""
    p = np.array(p, dtype=np.float64)
    p[..., 0] *= -1.0
    return p


def to_unity_quaternion(q) -> np.ndarray:
    """Right-handed (x, y, z, w) -> Unity left-handed (x, -y, -z, w); batched over leading dims."""
    q = np.array(q, dtype=np.float64)
    q[..., 1] *= -1.0
    q[..., 2] *= -1.0
    return q


# -- OSC encoding --------------------------------------------------------------------------------
def _osc_string(s: str) -> bytes:
    b = s.encode("utf-8") + b"\0"
    return b + b"\0" * (-len(b) % 4)


def osc_message(address: str, *args) -> bytes:
    """One OSC message; args are str (s), int (i) or float (f), checked, never guessed from numpy."""
    tags = ","
    payload = b""
    for a in args:
        if isinstance(a, str):
            tags += "s"
            payload += _osc_string(a)
        elif isinstance(a, bool) or not isinstance(a, (int, float)):
            raise TypeError(f"OSC argument {a!r} must be a Python str, int or float")
        elif isinstance(a, int):
            tags += "i"
            payload += struct.pack(">i", a)
        else:
            tags += "f"
            payload += struct.pack(">f", a)
    return _osc_string(address) + _osc_string(tags) + payload


_IMMEDIATELY = struct.pack(">Q", 1)


def osc_bundle(messages: Sequence[bytes]) -> bytes:
    """An OSC bundle with the "immediately" timetag."""
    return _osc_string("#bundle") + _IMMEDIATELY + b"".join(
        struct.pack(">i", len(m)) + m for m in messages)


def _bundle_size(message_sizes: Sequence[int]) -> int:
    return 16 + sum(4 + n for n in message_sizes)


# -- one frame -----------------------------------------------------------------------------------
BONE_POS = "/VMC/Ext/Bone/Pos"


@functools.lru_cache(maxsize=None)
def _bone_prefix(name: str) -> bytes:
    """A /VMC/Ext/Bone/Pos message up to its seven floats: address, type tags, the bone's name."""
    return _osc_string(BONE_POS) + _osc_string(",s" + "f" * 7) + _osc_string(name)


def frame_messages(root_m, bone_quats, bone_names: Sequence[str], rest_offsets_m, time_s: float,
                   ) -> list[bytes]:
    """The OSC messages of one frame (our convention in, Unity's on the wire)."""
    root_u = to_unity_position(np.asarray(root_m, dtype=np.float64).reshape(3))
    quats_u = to_unity_quaternion(np.asarray(bone_quats, dtype=np.float64))
    offsets_u = to_unity_position(np.asarray(rest_offsets_m, dtype=np.float64))
    if quats_u.shape != (len(bone_names), 4) or offsets_u.shape != (len(bone_names), 3):
        raise ValueError(f"{len(bone_names)} bones need (B, 4) quaternions and (B, 3) offsets, got "
                         f"{quats_u.shape} and {offsets_u.shape}")
    msgs = [osc_message("/VMC/Ext/Root/Pos", "root", *(float(v) for v in root_u),
                        0.0, 0.0, 0.0, 1.0)]
    norms = np.linalg.norm(quats_u, axis=1, keepdims=True)
    quats_u = quats_u / np.where(norms > 0, norms, 1.0)
    # what osc_message(BONE_POS, name, 7 floats) encodes, all bones at once: float32 big-endian
    # rows after each bone's fixed prefix (sent 60 times a second, from the playout thread)
    rows = np.concatenate([offsets_u, quats_u], axis=1).astype(">f4")
    msgs += [_bone_prefix(name) + row.tobytes() for name, row in zip(bone_names, rows)]
    msgs.append(osc_message("/VMC/Ext/OK", 1))
    msgs.append(osc_message("/VMC/Ext/T", float(time_s)))
    return msgs


def pack_datagrams(messages: Sequence[bytes], bundle: bool = True,
                   target_bytes: int = TARGET_DATAGRAM_BYTES) -> list[bytes]:
    """Split a frame's messages into datagrams; with bundles, each at most ``target_bytes``."""
    if not bundle:
        return list(messages)
    target_bytes = min(int(target_bytes), MAX_DATAGRAM_BYTES)
    out: list[bytes] = []
    current: list[bytes] = []
    for m in messages:
        if current and _bundle_size([len(x) for x in current] + [len(m)]) > target_bytes:
            out.append(osc_bundle(current))
            current = []
        current.append(m)
    if current:
        out.append(osc_bundle(current))
    return out


def parse_host_port(text: str, default_port: int = DEFAULT_VMC_PORT, flag: str = "--vmc") -> tuple[str, int]:
    """'HOST:PORT', 'HOST', '[v6addr]:PORT' or ':PORT' -> (host, port); UserError if malformed,
    naming ``flag`` (the option the text came from) and an example with ``default_port``."""
    text = text.strip()
    host, port = text, str(default_port)
    if text.startswith("["):
        end = text.find("]")
        if end < 0:
            raise UserError(f"{flag} {text!r}: unclosed '[' in the address; write [ADDR]:PORT.")
        host, rest = text[1:end], text[end + 1:]
        if rest:
            if not rest.startswith(":"):
                raise UserError(f"{flag} {text!r}: expected ':PORT' after ']'.")
            port = rest[1:]
    elif text.count(":") == 1:
        host, port = text.split(":")
    host = host or DEFAULT_VMC_HOST
    try:
        port_n = int(port)
    except ValueError:
        raise UserError(f"{flag} {text!r}: the port must be a number, e.g. 127.0.0.1:{default_port}.") from None
    if not 0 < port_n < 65536:
        raise UserError(f"{flag} {text!r}: the port must be between 1 and 65535.")
    return host, port_n


@dataclass
class VmcStats:
    frames: int = 0
    datagrams: int = 0
    bytes: int = 0
    send_errors: int = 0
    last_error: str | None = None
    max_datagram_bytes: int = 0


class VmcSender:
    """Send frames as VMC over UDP. Resolution failures are a UserError here, at start; send errors
    (nothing listening: ICMP port unreachable, a full buffer) are counted in ``stats``, never raised,
    and never block (the socket is non-blocking)."""

    def __init__(self, host: str, port: int, bone_names: Sequence[str], rest_offsets_m,
                 bundle: bool = True, target_datagram_bytes: int = TARGET_DATAGRAM_BYTES):
        unknown = [n for n in bone_names if n not in HUMAN_BODY_BONES]
        if unknown:
            raise ValueError(f"not HumanBodyBones names: {unknown}")
        self.bone_names = list(bone_names)
        self.rest_offsets_m = np.asarray(rest_offsets_m, dtype=np.float64).reshape(len(self.bone_names), 3)
        if np.any(np.linalg.norm(self.rest_offsets_m, axis=1) == 0):
            raise ValueError("bone rest offsets must not be zero (a receiver would collapse the avatar)")
        self.bundle = bool(bundle)
        self.target_datagram_bytes = int(target_datagram_bytes)
        self.stats = VmcStats()
        try:
            infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as exc:
            raise UserError(f"VMC host {host!r} does not resolve ({exc}); check --vmc HOST:PORT.") from None
        family, socktype, proto, _, addr = infos[0]
        self.address = addr
        self._sock = socket.socket(family, socktype, proto)
        try:
            self._sock.connect(addr)  # connected, so ICMP errors come back as ConnectionRefusedError
        except OSError as exc:
            self._sock.close()
            raise UserError(f"cannot send VMC to {host}:{port} ({exc.strerror or exc}); "
                            "check --vmc HOST:PORT.") from None
        self._sock.setblocking(False)

    def send_frame(self, root_m, bone_quats, time_s: float) -> int:
        """Send one frame; returns the number of datagrams that went out."""
        msgs = frame_messages(root_m, bone_quats, self.bone_names, self.rest_offsets_m, time_s)
        sent = 0
        for dgram in pack_datagrams(msgs, self.bundle, self.target_datagram_bytes):
            try:
                self._sock.send(dgram)
            except OSError as exc:  # ConnectionRefusedError, BlockingIOError, ENETUNREACH, ...
                self.stats.send_errors += 1
                self.stats.last_error = type(exc).__name__
                continue
            sent += 1
            self.stats.bytes += len(dgram)
            self.stats.max_datagram_bytes = max(self.stats.max_datagram_bytes, len(dgram))
        self.stats.datagrams += sent
        self.stats.frames += 1
        return sent

    def send_pose(self, pose, time_s: float) -> int:
        """Send a ``playout.HumanoidPose`` whose quats follow ``bone_names``."""
        return self.send_frame(pose.root_m, pose.quats, time_s)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
