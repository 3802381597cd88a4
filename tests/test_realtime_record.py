"""BVH recording survives kill -9; the JSONL log has complete lines."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bodyformer.model.motion.bvh import Bvh, BvhJoint, read_bvh
from bodyformer.realtime.clock import VirtualClock
from bodyformer.realtime.outputs.log import JsonlLog, frame_record, read_jsonl
from bodyformer.realtime.outputs.record import BvhRecorder

ROT = ["Zrotation", "Xrotation", "Yrotation"]


def _header():
    joints = [
        BvhJoint("Hips", -1, np.zeros(3), ["Xposition", "Yposition", "Zposition"] + ROT),
        BvhJoint("Spine", 0, np.array([0.0, 10.0, 0.0]), list(ROT)),
        BvhJoint("Head", 1, np.array([0.0, 20.0, 0.0]), list(ROT), end_site=np.array([0.0, 5.0, 0.0])),
    ]
    return Bvh(joints, 0.05)


def _row(i):
    return [i, 90.0, 0.5 * i, i % 7, 0.0, -3.0, 1.0, 2.0, 3.0, 0.25 * i, 0.0, 0.0]


def test_recorder_flushes_on_the_clock_and_on_close(tmp_path):
    clock = VirtualClock(0)
    path = tmp_path / "out.bvh"
    rec = BvhRecorder(path, _header(), clock=clock, flush_interval_s=1.0, max_pending_frames=1000)
    for i in range(15):
        rec.write_frame(_row(i))
        clock.advance_ns(50_000_000)
    # 15 frames over 0.75 s of clock time: nothing flushed yet, but the file is a valid BVH
    assert read_bvh(path).num_frames == 0
    for i in range(15, 25):
        rec.write_frame(_row(i))
        clock.advance_ns(50_000_000)
    assert read_bvh(path).num_frames == 21  # the write at t = 1.0 s flushed
    rec.close()
    bvh = read_bvh(path)
    assert bvh.num_frames == 25 and np.allclose(bvh.motion[24], _row(24), atol=1e-4)


_WRITER = r"""
import sys, numpy as np
sys.path.insert(0, sys.argv[2])
from test_realtime_record import _header, _row
from bodyformer.realtime.outputs.record import BvhRecorder
rec = BvhRecorder(sys.argv[1], _header(), max_pending_frames=5)
i = 0
while True:
    rec.write_frame(_row(i)); i += 1
"""


def test_recording_is_valid_after_kill_9(tmp_path):
    path = tmp_path / "killed.bvh"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), os.path.dirname(__file__)])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if path.exists() and path.stat().st_size > 4000:
                break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    bvh = read_bvh(path)
    assert bvh.num_frames >= 10 and bvh.num_frames % 5 == 0
    for i in range(bvh.num_frames):
        assert np.allclose(bvh.motion[i], _row(i), atol=1e-4)


def test_jsonl_log_lines(tmp_path):
    path = tmp_path / "log.jsonl"
    with JsonlLog(path) as log:
        log.write_frame(3, 1_000_000_000, 1_120_500_000, "SS", False, tick=9)
        log.write(frame_record(4, 1_050_000_000, 1_170_000_000, "LS", True, extra=np.float32(0.5)))
        # a line is complete as soon as it is written (no buffering): read it before close
        assert path.read_text().count("\n") == 2
    recs = read_jsonl(path)
    assert recs[0] == {"frame": 3, "pts_ns": 1_000_000_000, "sent_ns": 1_120_500_000,
                       "latency_ms": 120.5, "mode": "SS", "underrun": False, "tick": 9}
    assert recs[1]["underrun"] is True and recs[1]["extra"] == 0.5
    assert all(json.loads(line) for line in path.read_text().splitlines())


def test_jsonl_log_writes_the_rest_of_a_line_a_short_write_left(tmp_path, monkeypatch):
    import bodyformer.realtime.outputs.log as log_module

    real_write = os.write
    path = tmp_path / "short.jsonl"
    with JsonlLog(path) as log:
        # a write that takes at most 7 bytes at a time (a pipe, a signal, a filesystem near full)
        monkeypatch.setattr(log_module.os, "write",
                            lambda fd, data: real_write(fd, bytes(data[:7])) if fd == log._fd else real_write(fd, data))
        for k in range(5):
            log.write_frame(k, 1_000_000_000 + k, 1_150_000_000 + k, "SS", False)
        monkeypatch.undo()
        assert log.lines == 5
    assert [r["frame"] for r in read_jsonl(path)] == list(range(5))


_FULL_DISK = r"""
import resource, signal, sys
from bodyformer.model.errors import UserError
from bodyformer.realtime.outputs.log import JsonlLog
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (1000, resource.RLIM_INFINITY))   # a disk full at 1,000 bytes
log = JsonlLog(sys.argv[1])
try:
    for k in range(100):
        log.write_frame(k, 10**18 + k, 10**18 + k + 150_000_000, "SS", False)
except UserError as exc:
    print(exc)
log.close()
"""


def test_a_full_disk_leaves_the_jsonl_log_whole_lines_and_says_how_many(tmp_path):
    path = tmp_path / "full.jsonl"
    proc = subprocess.run([sys.executable, "-c", _FULL_DISK, str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    text = path.read_text()
    assert text.endswith("\n") and 0 < len(text) <= 1000       # no half line at the end
    recs = read_jsonl(path)                                       # every line parses
    assert [r["frame"] for r in recs] == list(range(len(recs)))
    assert f"it keeps its first {len(recs)} lines." in proc.stdout, proc.stdout


def test_a_failed_write_after_a_short_one_cuts_the_log_back_to_its_whole_lines(tmp_path, monkeypatch):
    import errno

    import bodyformer.realtime.outputs.log as log_module
    from bodyformer.model.errors import UserError

    real_write = os.write
    path = tmp_path / "cut.jsonl"
    log = JsonlLog(path)
    log.write_frame(0, 1, 2)
    calls = []

    def half_then_full(fd, data):
        if fd != log._fd:
            return real_write(fd, data)
        calls.append(len(data))
        if len(calls) == 1:
            return real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(log_module.os, "write", half_then_full)
    with pytest.raises(UserError, match="it keeps its first 1 lines"):
        log.write_frame(1, 3, 4)
    monkeypatch.undo()
    log.close()
    assert len(calls) == 2 and log.lines == 1
    assert [r["frame"] for r in read_jsonl(path)] == [0] and path.read_text().count("\n") == 1


def test_recorder_takes_pose_vectors_for_a_skeleton(tmp_path):
    from bodyformer.model.motion.skeleton import skeleton_from_bvh

    skel = skeleton_from_bvh(_header())
    path = tmp_path / "poses.bvh"
    rec = BvhRecorder.for_skeleton(path, skel, [0, 1, 2], fps=20.0)
    identity_6d = [1, 0, 0, 0, 1, 0]
    vec = np.array([0.1, 0.0, 0.0] + identity_6d * 3)  # Hips 10 cm along x, all rotations rest
    rec.write_pose(vec)
    rec.close()
    bvh = read_bvh(path)
    assert bvh.num_frames == 1 and bvh.frame_time_s == pytest.approx(0.05)
    assert bvh.motion[0, 0] == pytest.approx(10.0)  # centimetres in the file
    assert np.allclose(bvh.motion[0, 3:], 0.0, atol=1e-6)
