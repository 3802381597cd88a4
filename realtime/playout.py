"""Playout: a fixed-delay schedule from model poses to output frames (DESIGN "Time", Decision 10).

Conventions:

- ``HumanoidPose`` is the pose representation of every output: ``frame`` (model frame index k),
  ``pts_ns`` (capture time of frame k's first audio sample, CLOCK_MONOTONIC ns), ``root_m`` (3,)
  the root (Hips) translation in metres, ``quats`` (B, 4) one unit quaternion (x, y, z, w) per bone
  in the caller's bone order (local rotations, the humanoid's normalized T-pose frame for the
  humanoid outputs), and ``mode`` ("NS" | "SS" | "LS"). Positions and rotations are in the
  project's right-handed, Y-up frame; each output converts to its own wire convention.
- Model frames come at ``MODEL_FPS`` = 20. Output tick i of an ``out_fps`` stream shows model frame
  position ``u = i * MODEL_FPS / out_fps`` (fractional at 30 and 60 fps).
- At the model rate (out_fps = 20) the pose of frame k leaves at ``pts_k + delay_ns``.
  At 30 or 60 fps a tick between frames k and k+1 is a slerp (per bone, shortest arc) of their
  rotations and a lerp of their roots, so it needs frame k+1, which costs one more model frame:
  tick u leaves at ``pts(u) + delay_ns + FRAME_NS``, ``pts(u) = pts_k + frac(u) * FRAME_NS``.
- ``pts_k`` is the offered frame's own pts when known (so drift corrections of the capture clock are
  followed); a frame not yet offered is extrapolated from the newest offered one (in time or late)
  at 50 ms a frame.
- If a tick's poses are not there at its time, an underrun is counted, nothing waits, and the tick
  shows the newest pose there is of a frame up to its own: a pose that arrived after its tick
  (counted as ``late``) if there is one newer than the last sent, else the last pose sent again.
  So poses that are all late by more than the delay still move the avatar, a frame or more behind,
  instead of one held pose for as long as they stay late.
- The scheduler starts at the first offered frame (or ``start(frame, pts_ns)``) and never
  sends a tick before it. Once the stream's last frame is known (``end_at``), a tick between it
  and the frame after (never made) shows the last pose itself: at 30 fps an odd last frame has no
  tick of its own, and the avatar stops on the last pose, not two thirds of the way to it.

- The delay must cover the time a pose takes to be made (capture of its first sample to the pose
  in hand: its frame, the lookahead, the compute). ``suggested_delay_ms`` turns the measured p99
  of that time into the delay a run with too many underruns should have used.

``PlayoutScheduler`` is a pure state machine: ``offer()`` poses in, ``poll(now_ns)`` output frames
out, ``next_send_ns()`` for when to wake up. No threads, no clock reads.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bodyformer.model.motion.rotations import quat_slerp

MODEL_FPS = 20
FRAME_NS = 1_000_000_000 // MODEL_FPS
OUTPUT_FPS = (20, 30, 60)
UNDERRUN_HINT_FRACTION = 0.01   # above 1 % of ticks held, a run says what delay would have covered it
DELAY_MARGIN_MS = 10.0


def suggested_delay_ms(ready_p99_ms: float | None, delay_ms: int, underruns: int, ticks: int) -> int | None:
    """The --delay-ms that covers the p99 of capture-to-pose time with a margin, rounded up to 10 ms,
    when more than UNDERRUN_HINT_FRACTION of the ticks were underruns and it exceeds delay_ms; else None."""
    if ready_p99_ms is None or ticks <= 0 or underruns <= UNDERRUN_HINT_FRACTION * ticks:
        return None
    want = int(math.ceil((ready_p99_ms + DELAY_MARGIN_MS) / 10.0) * 10)
    return want if want > delay_ms else None


@dataclass
class HumanoidPose:
    """One model frame's pose for playout (see the module docstring for the conventions)."""

    frame: int
    pts_ns: int
    root_m: np.ndarray  # (3,)
    quats: np.ndarray  # (B, 4) x, y, z, w
    mode: str = "NS"

    def __post_init__(self):
        self.root_m = np.asarray(self.root_m, dtype=np.float64).reshape(3)
        self.quats = np.asarray(self.quats, dtype=np.float64)
        if self.quats.ndim != 2 or self.quats.shape[1] != 4:
            raise ValueError(f"quats must be (B, 4), got {self.quats.shape}")


@dataclass(frozen=True)
class OutputFrame:
    """One output tick: send ``pose`` at ``send_ns`` (the scheduled time)."""

    tick: int  # output tick index i
    send_ns: int  # scheduled send time
    pts_ns: int  # capture time the pose stands for; latency = actual send time - pts_ns
    frame: int  # model frame k = floor(u)
    phase: float  # u - k, in [0, 1)
    pose: HumanoidPose | None  # None only before any pose was ever ready (nothing to hold)
    interpolated: bool
    underrun: bool


def lerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    return (1.0 - t) * np.asarray(a, np.float64) + t * np.asarray(b, np.float64)


def interpolate_pose(p0: HumanoidPose, p1: HumanoidPose, t: float) -> HumanoidPose:
    """The pose a fraction ``t`` of the way from p0 to p1 (slerp per bone, lerp of the root)."""
    return HumanoidPose(
        frame=p0.frame,
        pts_ns=int(round(p0.pts_ns + t * (p1.pts_ns - p0.pts_ns))),
        root_m=lerp(p0.root_m, p1.root_m, t),
        quats=quat_slerp(p0.quats, p1.quats, t),
        mode=p0.mode if t < 0.5 else p1.mode,
    )


@dataclass
class PlayoutStats:
    sent: int = 0
    underruns: int = 0
    interpolated: int = 0
    late: int = 0  # poses offered after a tick that needed them had gone out as an underrun


class PlayoutScheduler:
    """Fixed-delay playout of model poses at an output rate (see module docstring)."""

    def __init__(self, delay_ns: int, out_fps: int = MODEL_FPS):
        if out_fps not in OUTPUT_FPS:
            raise ValueError(f"output rate must be one of {OUTPUT_FPS} fps, got {out_fps}")
        if delay_ns < 0:
            raise ValueError("playout delay cannot be negative")
        self.delay_ns = int(delay_ns)
        self.out_fps = int(out_fps)
        self.interpolating = out_fps != MODEL_FPS
        # tick i shows model frame position u = i * num / den
        g = math.gcd(MODEL_FPS, out_fps)
        self._num, self._den = MODEL_FPS // g, out_fps // g
        self.extra_delay_ns = FRAME_NS if self.interpolating else 0
        self._poses: dict[int, HumanoidPose] = {}
        self._newest: HumanoidPose | None = None  # newest offered, for extrapolating pts
        self._anchor: tuple[int, int] | None = None  # (frame, pts_ns) of the start
        self._next_tick: int | None = None
        self._waiting_for: set[int] = set()  # frames an underrun tick wanted
        self._last_sent: HumanoidPose | None = None
        self._newest_late: HumanoidPose | None = None  # newest pose offered after its tick went out
        self._last_frame: int | None = None  # the stream's last frame, once known (end_at)
        self.stats = PlayoutStats()

    @property
    def total_delay_ns(self) -> int:
        """Send time minus pts for a frame-aligned tick: the delay plus interpolation's frame."""
        return self.delay_ns + self.extra_delay_ns

    def start(self, frame: int, pts_ns: int) -> None:
        """Anchor the schedule: the first tick shows model frame ``frame`` captured at ``pts_ns``."""
        if self._next_tick is not None:
            return
        self._next_tick = -(-frame * self._den // self._num)  # first tick with u >= frame
        self._anchor = (int(frame), int(pts_ns))

    def end_at(self, frame: int) -> None:
        """The stream ends at model frame `frame`: a tick between it and the next frame (there is
        none) shows it as it is, not interpolated and not an underrun."""
        self._last_frame = int(frame)

    def offer(self, pose: HumanoidPose) -> None:
        """A model pose is ready (any order; normally increasing frames)."""
        self.start(pose.frame, pose.pts_ns)
        if pose.frame in self._waiting_for:
            self._waiting_for.discard(pose.frame)
            self.stats.late += 1
        if pose.frame < self._tick_frame(self._next_tick)[0]:
            # no tick to come shows it in time; an underrun may still show it, late
            if self._newest_late is None or pose.frame > self._newest_late.frame:
                self._newest_late = pose
            return
        if self._newest is None or pose.frame >= self._newest.frame:
            self._newest = pose
        self._poses[pose.frame] = pose

    # -- the schedule ----------------------------------------------------------------------------
    def _tick_frame(self, tick: int) -> tuple[int, float]:
        k, rem = divmod(tick * self._num, self._den)
        return k, rem / self._den

    def pts_of_frame(self, k: int) -> int:
        pose = self._poses.get(k)
        if pose is not None:
            return pose.pts_ns
        # from the newest pose offered, in time or late (poses that stay late still carry the
        # capture clock's drift corrections), else from the start
        known = [p for p in (self._newest, self._newest_late) if p is not None]
        newest = max(known, key=lambda p: p.frame) if known else None
        ref = (newest.frame, newest.pts_ns) if newest is not None else self._anchor
        return ref[1] + (k - ref[0]) * FRAME_NS

    def send_ns_of_tick(self, tick: int) -> int:
        k, phase = self._tick_frame(tick)
        pts_u = self.pts_of_frame(k) + phase * FRAME_NS
        return int(round(pts_u)) + self.delay_ns + self.extra_delay_ns

    def next_send_ns(self) -> int | None:
        """When the next tick is due, or None before anything was offered."""
        if self._next_tick is None:
            return None
        return self.send_ns_of_tick(self._next_tick)

    def poll(self, now_ns: int) -> list[OutputFrame]:
        """Every tick due at ``now_ns`` (send time <= now), in order; never waits."""
        out: list[OutputFrame] = []
        if self._next_tick is None:
            return out
        while True:
            tick = self._next_tick
            send_ns = self.send_ns_of_tick(tick)
            if send_ns > now_ns:
                break
            out.append(self._make(tick, send_ns))
            self._next_tick = tick + 1
        self._forget_before(self._tick_frame(self._next_tick)[0])
        return out

    def _make(self, tick: int, send_ns: int) -> OutputFrame:
        k, phase = self._tick_frame(tick)
        pts_ns = send_ns - self.delay_ns - self.extra_delay_ns
        between = phase > 0 and k != self._last_frame     # the last frame has no next to move to
        needed = [k, k + 1] if between else [k]
        missing = [f for f in needed if f not in self._poses]
        interpolated = False
        if not missing:
            if between:
                pose = interpolate_pose(self._poses[k], self._poses[k + 1], phase)
                interpolated = True
                self.stats.interpolated += 1
            else:
                pose = self._poses[k]
        else:
            self.stats.underruns += 1
            self._waiting_for.update(missing)
            pose = self._hold(k)
        self._last_sent = pose
        if pose is not None:
            self.stats.sent += 1
        return OutputFrame(tick, send_ns, pts_ns, k, phase, pose, interpolated, bool(missing))

    def _hold(self, k: int) -> HumanoidPose | None:
        """What an underrun tick of frame k shows: the newest pose of a frame up to k there is (one
        that came late, or frame k itself when k + 1 is missing), else the last pose sent."""
        best = self._last_sent
        for pose in (self._newest_late, self._poses.get(k)):
            if pose is not None and pose.frame <= k and (best is None or pose.frame > best.frame):
                best = pose
        return best

    def _forget_before(self, k: int) -> None:
        for old in [f for f in self._poses if f < k]:
            del self._poses[old]
