"""The Python clients (clients/python/) run as users run them, against a real stream on 127.0.0.1.

The stream is the synthetic replayer through a real WsServer (`pose_stream` fixture: the one place to
switch to `bodyformer live`); VMC datagrams are built with python-osc, as a VMC sender would.
"""
from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pythonosc.osc_bundle_builder import OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder


CLIENTS = Path(__file__).resolve().parents[1] / "clients" / "python"
sys.path.insert(0, str(CLIENTS))
import subscriber  # noqa: E402
import vmc_receiver  # noqa: E402

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def pose_stream(live_server):
    """The clients against a running `bodyformer live --input FILE.wav` (tests/conftest.py)."""
    yield live_server.ws_url


def _run(script: str, *args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(CLIENTS / script), *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("script", ["subscriber.py", "vmc_receiver.py", "latency_probe.py"])
def test_every_client_has_help(script):
    result = _run(script, "--help")
    assert result.returncode == 0 and "usage:" in result.stdout


# ---------------------------------------------------------------- subscriber

def test_subscriber_records_jsonl_and_a_bvh_that_reproduces_the_rotations(pose_stream, tmp_path):
    from bodyformer.model.motion.bvh import read_bvh
    from bodyformer.model.motion.rotations import euler_to_matrix, quat_to_matrix

    jsonl, bvh_path = tmp_path / "rec.jsonl", tmp_path / "rec.bvh"
    result = _run("subscriber.py", "--url", pose_stream, "--jsonl", str(jsonl), "--bvh", str(bvh_path),
                  "--count", "30", "--quiet")
    assert result.returncode == 0, result.stderr
    messages = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert messages[0]["type"] == "hello"
    poses = [m for m in messages if m["type"] == "pose"]
    assert len(poses) == 30

    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(bvh_path.stat().st_mode) == 0o666 & ~mask      # as open() makes it, not 0600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.bvh", "rec.jsonl"]   # no temporary left

    bvh = read_bvh(bvh_path)
    joints = messages[0]["skeleton"]["joints"]
    assert [j.name for j in bvh.joints] == [j["name"] for j in joints]
    assert bvh.num_frames == 30 and abs(bvh.fps - 20) < 1e-6
    np.testing.assert_allclose(bvh.joints[1].offset, np.asarray(joints[1]["offset"]) * 100, atol=1e-4)
    slices = bvh.channel_slices()
    for row, pose in zip(bvh.motion[[0, 17]], [poses[0], poses[17]]):
        np.testing.assert_allclose(row[:3], np.asarray(pose["root"]) * 100, atol=1e-4)
        for i, joint in enumerate(bvh.joints):
            channels = row[slices[i]][-3:]
            assert joint.channels[-3:] == ["Zrotation", "Xrotation", "Yrotation"]
            R = euler_to_matrix(np.asarray(channels), "ZXY")
            np.testing.assert_allclose(R, quat_to_matrix(np.asarray(pose["rot"][i])), atol=1e-4)


def test_subscriber_prints_one_json_line_per_message(pose_stream):
    result = _run("subscriber.py", "--url", pose_stream, "--count", "3")
    assert result.returncode == 0, result.stderr
    kinds = [json.loads(line)["type"] for line in result.stdout.splitlines()]
    assert kinds[0] == "hello" and kinds.count("pose") == 3


def test_subscriber_says_clearly_when_nothing_listens():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    result = _run("subscriber.py", "--url", f"ws://127.0.0.1:{port}/", "--count", "1")
    assert result.returncode == 2 and "cannot connect" in result.stderr
    assert "Traceback" not in result.stderr


def test_zxy_euler_angles_recompose_the_quaternion():
    from bodyformer.model.motion.rotations import euler_to_matrix, quat_to_matrix

    rng = np.random.default_rng(3)
    for q in rng.normal(size=(50, 4)):
        q /= np.linalg.norm(q)
        angles = subscriber.quat_to_zxy_degrees(q)
        np.testing.assert_allclose(euler_to_matrix(np.asarray(angles), "ZXY"), quat_to_matrix(q), atol=1e-9)


# ---------------------------------------------------------------- latency probe

def test_latency_probe_measures_capture_to_arrival(pose_stream):
    result = _run("latency_probe.py", "--url", pose_stream, "--count", "20", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["poses"] == 20 and report["missing"] == 0 and report["out_of_order"] == 0
    # the replayer stamps pts_ns at least 71 ms before it sends; arrival is after sending
    assert report["latency_ms"]["p50"] >= 71
    assert 0 <= report["transport_ms"]["p50"] <= report["latency_ms"]["p50"]


# ---------------------------------------------------------------- VMC receiver

def _vmc_bundle(bones: list[str], t_s: float, timetag: float | None = None) -> bytes:
    builder = OscBundleBuilder(timetag if timetag is not None else 0)
    root = OscMessageBuilder("/VMC/Ext/Root/Pos")
    root.add_arg("root")
    for v in (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0):
        root.add_arg(float(v), "f")
    builder.add_content(root.build())
    for name in bones:
        msg = OscMessageBuilder("/VMC/Ext/Bone/Pos")
        msg.add_arg(name)
        for v in (0.0, 0.1, 0.0, 0.0, 0.0, 0.38268343, 0.92387953):
            msg.add_arg(float(v), "f")
        builder.add_content(msg.build())
    ok = OscMessageBuilder("/VMC/Ext/OK")
    ok.add_arg(1, "i")
    builder.add_content(ok.build())
    t = OscMessageBuilder("/VMC/Ext/T")
    t.add_arg(float(t_s), "f")
    builder.add_content(t.build())
    return builder.build().dgram


def test_osc_parser_reads_vmc_bundles_and_refuses_garbage():
    data = _vmc_bundle(["Hips", "LeftUpperArm"], 1.5, timetag=time.time() + 3600)
    messages = vmc_receiver.parse_osc_packet(data)
    assert [a for a, _ in messages] == ["/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos", "/VMC/Ext/Bone/Pos",
                                        "/VMC/Ext/OK", "/VMC/Ext/T"]
    assert messages[2][1][0] == "LeftUpperArm" and len(messages[2][1]) == 8
    assert messages[3][1] == [1] and messages[4][1] == [1.5]
    for bad in (b"", b"abc", b"/VMC\x00\x00\x00\x00,f\x00\x00", b"#bundle\x00" + b"\x00" * 8 + b"\x00\x00\x01\x00",
                b"/x\x00\x00,q\x00\x00", b"\xff\xfe\x00\x00", data[:-4]):
        with pytest.raises(vmc_receiver.OscError):
            vmc_receiver.parse_osc_packet(bad)


def test_vmc_receiver_shows_bones_rate_sizes_and_counts_bad_datagrams():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    proc = subprocess.Popen([sys.executable, str(CLIENTS / "vmc_receiver.py"), "--port", str(port),
                             "--seconds", "2.5", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert "listening" in proc.stderr.readline()
        bones = ["Hips", "Spine", "Chest", "Neck", "Head", "LeftUpperArm", "RightUpperArm"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            for k in range(30):
                # a far-future timetag must not make the receiver wait
                sender.sendto(_vmc_bundle(bones, k / 60, timetag=time.time() + 3600 if k == 5 else None),
                              ("127.0.0.1", port))
                if k % 10 == 0:
                    sender.sendto(b"\x00garbage!", ("127.0.0.1", port))
                time.sleep(1 / 60)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    report = json.loads(out)
    assert report["bad_datagrams"] == 3
    assert report["datagrams"] == 33
    assert report["frames"] == 30 and report["root_messages"] == 30
    assert report["bones"] == {name: 30 for name in sorted(bones)}
    assert report["bad_argument_types"] == 0 and report["non_unit_quaternions"] == 0
    assert report["size_max"] <= vmc_receiver.MAX_SAFE_DATAGRAM_BYTES and report["oversized_datagrams"] == 0
    assert report["frames_per_s"] > 0


def test_vmc_stats_flag_int_arguments_and_non_unit_quaternions():
    stats = vmc_receiver.VmcStats()
    msg = OscMessageBuilder("/VMC/Ext/Bone/Pos")
    msg.add_arg("Hips")
    for v in (0, 0, 0):
        msg.add_arg(v, "i")                 # ints where floats belong: receivers skip these
    for v in (0.0, 0.0, 0.0, 1.0):
        msg.add_arg(v, "f")
    stats.feed(msg.build().dgram, 0.0)
    msg = OscMessageBuilder("/VMC/Ext/Bone/Pos")
    msg.add_arg("Hips")
    for v in (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0):
        msg.add_arg(v, "f")
    stats.feed(msg.build().dgram, 0.1)
    summary = stats.summary()
    assert summary["bad_argument_types"] == 1 and summary["non_unit_quaternions"] == 1
