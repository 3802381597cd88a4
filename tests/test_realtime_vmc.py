"""VMC over real UDP on 127.0.0.1, decoded by python-osc's parsers (no dispatcher timing)."""
import socket

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

from bodyformer.model.errors import UserError
from bodyformer.model.motion.rotations import quat_normalize
from bodyformer.realtime.outputs.vmc import (GENERIC_REST_OFFSETS_M, HUMAN_BODY_BONES,
                                             MAX_DATAGRAM_BYTES, VmcSender, frame_messages, osc_message,
                                             pack_datagrams, parse_host_port, to_unity_position,
                                             to_unity_quaternion)

BONES = list(GENERIC_REST_OFFSETS_M)
OFFSETS = np.array([GENERIC_REST_OFFSETS_M[b] for b in BONES])


def _random_quats(rng, n):
    return quat_normalize(rng.normal(size=(n, 4)))


def _messages(dgram):
    """All messages of one datagram, flattening bundles."""
    if OscBundle.dgram_is_bundle(dgram):
        out = []
        for item in OscBundle(dgram):
            out.extend([item] if isinstance(item, OscMessage) else _messages(item.dgram))
        return out
    return [OscMessage(dgram)]


@pytest.fixture
def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    yield sock
    sock.close()


def _receive_frames(sock, n_frames):
    """Datagrams until n_frames /VMC/Ext/T messages were seen."""
    dgrams, frames = [], []
    current = []
    while len(frames) < n_frames:
        d = sock.recv(65536)
        dgrams.append(d)
        for m in _messages(d):
            current.append(m)
            if m.address == "/VMC/Ext/T":
                frames.append(current)
                current = []
    return dgrams, frames


@pytest.mark.parametrize("bundle", [True, False])
def test_receiver_sees_vmc_frames(receiver, bundle):
    rng = np.random.default_rng(0)
    port = receiver.getsockname()[1]
    sender = VmcSender("127.0.0.1", port, BONES, OFFSETS, bundle=bundle)
    quats = [_random_quats(rng, len(BONES)) for _ in range(3)]
    for i, q in enumerate(quats):
        sender.send_frame(np.float32([0.1, 0.02, -0.3]), q, time_s=np.float64(i / 60))
    dgrams, frames = _receive_frames(receiver, 3)
    sender.close()
    assert all(len(d) <= MAX_DATAGRAM_BYTES for d in dgrams)
    if bundle:
        assert max(len(d) for d in dgrams) <= 1200 and len(dgrams) == 3 * 2  # 22 bones: two bundles
    for i, msgs in enumerate(frames):
        addresses = [m.address for m in msgs]
        assert addresses[0] == "/VMC/Ext/Root/Pos"
        assert addresses.count("/VMC/Ext/T") == 1 and addresses[-1] == "/VMC/Ext/T"
        assert "/VMC/Ext/OK" in addresses
        root = msgs[0].params
        assert root[0] == "root" and root[1:4] == pytest.approx([-0.1, 0.02, -0.3], abs=1e-6)
        bones = [m for m in msgs if m.address == "/VMC/Ext/Bone/Pos"]
        assert [b.params[0] for b in bones] == BONES
        assert set(BONES) <= set(HUMAN_BODY_BONES)
        for b, q_ours, off in zip(bones, quats[i], OFFSETS):
            assert all(type(v) is float for v in b.params[1:])  # floats on the wire, never ints
            q = np.array(b.params[4:8])
            assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5)
            assert q == pytest.approx([q_ours[0], -q_ours[1], -q_ours[2], q_ours[3]], abs=1e-6)
            assert np.linalg.norm(b.params[1:4]) > 0.01
            assert b.params[1:4] == pytest.approx([-off[0], off[1], off[2]], abs=1e-6)
        ok = [m for m in msgs if m.address == "/VMC/Ext/OK"][0]
        assert ok.params == [1]
        assert msgs[-1].params[0] == pytest.approx(i / 60, abs=1e-6)
    assert sender.stats.send_errors == 0 and sender.stats.frames == 3


def test_many_bones_split_into_bundles_under_the_limit():
    names = [n for n in HUMAN_BODY_BONES if n != "Hips"][:50]
    msgs = frame_messages([0, 0, 0], np.tile([0, 0, 0, 1.0], (50, 1)), names, np.ones((50, 3)), 0.0)
    dgrams = pack_datagrams(msgs, bundle=True)
    assert len(dgrams) >= 4 and all(len(d) <= 1200 for d in dgrams)
    flat = [m.address for d in dgrams for m in _messages(d)]
    assert len(flat) == 53 and flat[-1] == "/VMC/Ext/T"
    bones_per_bundle = [sum(m.address.endswith("Bone/Pos") for m in _messages(d)) for d in dgrams]
    assert max(bones_per_bundle) in range(12, 16)


def test_a_frames_bone_messages_are_the_generic_osc_encoding_byte_for_byte():
    """frame_messages packs every bone at once; each message is what osc_message makes of it,
    for random unit quaternions, unnormalised ones and a zero one (sent as it is)."""
    rng = np.random.default_rng(3)
    quats = np.concatenate([_random_quats(rng, len(BONES) - 2), [[0.0, 0.0, 0.0, 0.0], [1.0, 2.0, -2.0, 4.0]]])
    msgs = frame_messages([0.1, 0.9, -0.2], quats, BONES, OFFSETS, 2.5)
    assert len(msgs) == len(BONES) + 3
    qu, pu = to_unity_quaternion(quats), to_unity_position(OFFSETS)
    for i, name in enumerate(BONES):
        q = qu[i] / (np.linalg.norm(qu[i]) or 1.0)
        want = osc_message("/VMC/Ext/Bone/Pos", name, *(float(v) for v in pu[i]), *(float(v) for v in q))
        assert msgs[1 + i] == want, name
    last = OscMessage(msgs[len(BONES)])
    assert last.params[0] == BONES[-1] and np.allclose(last.params[4:], [0.2, -0.4, 0.4, 0.8], atol=1e-7)


def test_unity_conversion():
    assert to_unity_position([1.0, 2.0, 3.0]).tolist() == [-1.0, 2.0, 3.0]
    assert to_unity_quaternion([0.1, 0.2, 0.3, 0.9]).tolist() == [0.1, -0.2, -0.3, 0.9]


def test_nothing_listening_is_counted_not_raised():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # now nothing listens there: loopback answers with ICMP port unreachable
    sender = VmcSender("127.0.0.1", port, BONES, OFFSETS)
    for _ in range(5):
        sender.send_frame([0, 0, 0], np.tile([0, 0, 0, 1.0], (len(BONES), 1)), 0.0)
    sender.close()
    assert sender.stats.frames == 5
    assert sender.stats.send_errors >= 1 and sender.stats.last_error == "ConnectionRefusedError"


def test_unresolvable_host_is_a_user_error():
    with pytest.raises(UserError, match="nosuchhost.invalid"):
        VmcSender("nosuchhost.invalid", 39539, BONES, OFFSETS)


def test_bad_bones_and_addresses():
    with pytest.raises(ValueError):
        VmcSender("127.0.0.1", 39539, ["LeftArm"], [[0.1, 0, 0]])
    with pytest.raises(ValueError):
        VmcSender("127.0.0.1", 39539, ["Hips"], [[0, 0, 0]])
    assert parse_host_port("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert parse_host_port("[::1]:9000") == ("::1", 9000)
    assert parse_host_port("myhost") == ("myhost", 39539)
    with pytest.raises(UserError, match=r"^--vmc 'host:port'"):
        parse_host_port("host:port")
    with pytest.raises(UserError, match=r"^--ws '127.0.0.1:abc'.*127.0.0.1:8765"):
        parse_host_port("127.0.0.1:abc", 8765, "--ws")
