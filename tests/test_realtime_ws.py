"""The WebSocket output server: message formats, request policy, and real clients on 127.0.0.1."""
from __future__ import annotations

import asyncio
import json
import math
import shutil
import socket
import threading
import time

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from bodyformer.model.errors import UserError
from bodyformer.realtime.outputs.replay import SYNTHETIC_SKELETON, synthetic_frames, synthetic_hello
from bodyformer.realtime.outputs.ws import (STATIC_DIR, ClientQueue, WsServer, encode_message,
                                           host_allowed, make_hello_message, make_pose_message,
                                           make_stats_message, make_words_message, origin_allowed,
                                           resolve_static_path, viewer_problem, VIEWER_LIBRARIES)
from raw_http import exchange, status


# ---------------------------------------------------------------- pure parts

def test_pose_message_carries_one_whole_frame_in_the_design_format():
    msg = make_pose_message(7, 1_000, 2_000, "SS", (0.1, 0.9, 0.0),
                            [(0, 0, 0, 1), (0.0, 0.7071068, 0.0, 0.7071068)],
                            {"hips": (0, 0, 0, 1), "leftUpperArm": (0, 0, 0.5, 0.8660254)})
    assert msg == {"type": "pose", "frame": 7, "pts_ns": 1000, "sent_ns": 2000, "mode": "SS",
                   "root": [0.1, 0.9, 0.0], "rot": [[0, 0, 0, 1], [0.0, 0.707107, 0.0, 0.707107]],
                   "humanoid": {"hips": [0, 0, 0, 1], "leftUpperArm": [0, 0, 0.5, 0.866025]}}
    assert json.loads(encode_message(msg)) == msg
    with pytest.raises(ValueError):
        make_pose_message(0, 0, 0, "SS", (0, 0, 0), [(0, 0, 0, 1)], {"tail": (0, 0, 0, 1)})
    with pytest.raises(ValueError):
        make_pose_message(0, 0, 0, "XX", (0, 0, 0), [(0, 0, 0, 1)])
    with pytest.raises(ValueError):
        make_pose_message(0, 0, 0, "NS", (0, 0, math.nan), [(0, 0, 0, 1)])
    with pytest.raises(ValueError):
        make_pose_message(0, 0, 0, "NS", (0, 0, 0), [(0, 0, 1)])


def test_hello_stats_words_messages():
    hello = synthetic_hello({"lookahead_ms": 50, "delay_ms": 120, "checkpoint": "x.pt"})
    assert hello["type"] == "hello" and hello["protocol"] == 1 and hello["fps"] == 20
    assert hello["clock"] == "CLOCK_MONOTONIC" and hello["skeleton"]["units"] == "m"
    joints = hello["skeleton"]["joints"]
    assert [j["name"] for j in joints] == [s[0] for s in SYNTHETIC_SKELETON]
    assert joints[0] == {"name": "Hips", "parent": None, "offset": [0.0, 0.95, 0.0], "humanoid": "hips"}
    assert hello["config"]["delay_ms"] == 120
    with pytest.raises(ValueError):   # a parent must come before its child
        make_hello_message([{"name": "A", "parent": "B", "offset": [0, 0, 0], "humanoid": None}])
    stats = make_stats_message({"p50": 91.234, "p95": 120.0, "p99": 130.0}, 2, 20, "LS")
    assert stats == {"type": "stats", "latency_ms": {"p50": 91.23, "p95": 120.0, "p99": 130.0},
                     "underruns": 2, "fps": 20.0, "mode": "LS"}
    words = make_words_message([{"w": "hello", "start_ns": 1, "end_ns": 2}])
    assert words == {"type": "words", "words": [{"w": "hello", "start_ns": 1, "end_ns": 2, "final": True}]}


def test_host_policy_refuses_names_that_could_be_rebound():
    assert host_allowed("127.0.0.1:8765", 8765)
    assert host_allowed("localhost:8765", 8765)
    assert host_allowed("[::1]:8765", 8765)
    assert host_allowed("192.168.1.5:8765", 8765)          # an IP literal cannot be rebound
    assert not host_allowed("evil.example:8765", 8765)
    assert not host_allowed("127.0.0.1:9999", 8765)
    assert not host_allowed("127.0.0.1", 8765)              # no port means 80
    assert not host_allowed(None, 8765) and not host_allowed("", 8765)
    assert not host_allowed("user@127.0.0.1:8765", 8765)
    assert host_allowed("studio.lan:8765", 8765, ["studio.lan"])


def test_origin_policy_accepts_only_the_own_page_or_allowed_origins():
    host = "127.0.0.1:8765"
    assert origin_allowed(None, host)                       # not a browser
    assert origin_allowed("http://127.0.0.1:8765", host)
    assert origin_allowed("http://localhost:8765", host)
    assert not origin_allowed("http://evil.example", host)
    assert not origin_allowed("http://127.0.0.1:8000", host)
    assert not origin_allowed("null", host)
    assert origin_allowed("https://meet.example", host, ["https://meet.example"])


def test_static_paths_stay_inside_the_viewer_folder(tmp_path):
    root = tmp_path / "web"
    (root / "js").mkdir(parents=True)
    (root / "index.html").write_text("<html></html>")
    (root / "js" / "main.js").write_text("//")
    (root / ".secret.js").write_text("//")
    (tmp_path / "outside.js").write_text("//")
    (root / "link.js").symlink_to(tmp_path / "outside.js")
    (root / "inner.js").symlink_to(root / "js" / "main.js")
    assert resolve_static_path(root, "/") == (root / "index.html").resolve()
    assert resolve_static_path(root, "/js/main.js?v=1") == (root / "js" / "main.js").resolve()
    assert resolve_static_path(root, "/inner.js") == (root / "js" / "main.js").resolve()
    for bad in ("/../outside.js", "/js/../../outside.js", "/%2e%2e/outside.js", "/js/%2E%2E/%2e%2e/outside.js",
                "//etc/passwd", "/link.js", "/.secret.js", "/js\\..\\..\\outside.js", "js/main.js",
                "/nothere.js", "/js", "/index.html%00.js", "/C:/x.js"):
        assert resolve_static_path(root, bad) is None, bad


def test_viewer_problem_names_what_is_missing_and_how_to_get_it(tmp_path):
    web = tmp_path / "web"
    web.mkdir()
    assert "checkout" in viewer_problem(web) and "index.html" in viewer_problem(web)  # a pip install
    (web / "index.html").write_text("<html></html>")
    assert "make web" in viewer_problem(web)          # a checkout before `npm ci`
    for lib in VIEWER_LIBRARIES[:-1]:
        (web / lib).parent.mkdir(parents=True, exist_ok=True)
        (web / lib).write_text("//")
    assert VIEWER_LIBRARIES[-1] in viewer_problem(web)
    (web / VIEWER_LIBRARIES[-1]).parent.mkdir(parents=True, exist_ok=True)
    (web / VIEWER_LIBRARIES[-1]).write_text("//")
    assert viewer_problem(web) is None


def test_client_queue_newest_pose_wins_and_keeps_other_messages():
    q = ClientQueue(max_poses=2, max_other=3)
    q.push("hello", "H")
    for k in range(5):
        q.push("pose", f"P{k}")
    q.push("stats", "S")
    assert [q.pop() for _ in range(len(q))] == ["H", "P3", "P4", "S"]
    assert q.dropped_poses == 3 and q.pop() is None


# ---------------------------------------------------------------- real sockets

def _pose(frame: int) -> dict:
    build = next(synthetic_frames())
    now = time.monotonic_ns()
    return build(frame, now - 50_000_000, now)


class _Publisher:
    """Publishes synthetic poses from another thread, as the engine would."""

    def __init__(self, server: WsServer, hz: float = 50):
        self.server, self.period_s = server, 1 / hz
        self.frame = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        builds = synthetic_frames()
        while not self._stop.wait(self.period_s):
            now = time.monotonic_ns()
            self.server.publish(next(builds)(self.frame, now - 50_000_000, now))
            self.frame += 1

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


@pytest.fixture
def viewer_dir(tmp_path):
    """The viewer's folder as `make web` leaves it: the real page and scripts, and a stand-in module at
    each library path, so these tests of the HTTP server do not depend on npm having run (the
    browser test loads the real libraries)."""
    web = tmp_path / "web"
    shutil.copytree(STATIC_DIR, web, ignore=shutil.ignore_patterns("node_modules"))
    for lib in VIEWER_LIBRARIES:
        (web / lib).parent.mkdir(parents=True, exist_ok=True)
        (web / lib).write_text("export {};\n")
    return web


@pytest.fixture
def server(viewer_dir):
    srv = WsServer("127.0.0.1", 0, hello=synthetic_hello(), evict_after_s=1.0, ping_interval_s=0.3,
                   static_dir=viewer_dir)
    srv.start()
    yield srv
    srv.stop()


def _uri(server: WsServer) -> str:
    return f"ws://127.0.0.1:{server.port}/"


def test_hello_first_then_poses_and_late_joiner_gets_hello(server):
    async def run():
        async with connect(_uri(server)) as first:
            assert json.loads(await first.recv())["type"] == "hello"
            with _Publisher(server):
                frames = [json.loads(await first.recv()) for _ in range(5)]
                assert [m["type"] for m in frames] == ["pose"] * 5
                assert [m["frame"] for m in frames] == sorted(m["frame"] for m in frames)
                assert all(len(m["rot"]) == len(SYNTHETIC_SKELETON) for m in frames)
                async with connect(_uri(server)) as late:
                    hello = json.loads(await late.recv())
                    assert hello["type"] == "hello"
                    assert hello == synthetic_hello()
                    assert json.loads(await late.recv())["type"] == "pose"
    asyncio.run(run())


def test_a_new_hello_reaches_connected_and_later_clients(server):
    async def run():
        async with connect(_uri(server)) as ws:
            await ws.recv()
            new_hello = synthetic_hello({"checkpoint": "other.pt"})
            server.publish(new_hello)
            assert json.loads(await ws.recv())["config"]["checkpoint"] == "other.pt"
        async with connect(_uri(server)) as ws:
            assert json.loads(await ws.recv())["config"]["checkpoint"] == "other.pt"
    asyncio.run(run())


def _stalled_client(port: int) -> socket.socket:
    """Completes the WebSocket handshake, then never reads again."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                  "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def test_a_stalled_client_is_evicted_and_does_not_stall_the_others(server):
    async def run():
        async with connect(_uri(server)) as healthy:
            await healthy.recv()
            stalled = _stalled_client(server.port)
            try:
                with _Publisher(server) as pub:
                    first = pub.frame
                    received = []
                    deadline = time.monotonic() + 20
                    while server.evicted == 0 and time.monotonic() < deadline:
                        msg = json.loads(await asyncio.wait_for(healthy.recv(), 5))
                        if msg["type"] == "pose":
                            received.append(msg["frame"])
                    last = pub.frame
                    assert server.evicted == 1, "the stalled client was never dropped"
                    # the healthy client kept getting poses, in order, while the other one hung
                    assert received == sorted(received)
                    assert len(received) >= 0.8 * (last - first - 2)
                    assert server.client_count == 1
                    more = json.loads(await asyncio.wait_for(healthy.recv(), 5))
                    assert more["type"] == "pose"
            finally:
                stalled.close()
    asyncio.run(run())


def test_foreign_origin_gets_403_and_allowed_origins_connect():
    srv = WsServer("127.0.0.1", 0, hello=synthetic_hello(), allow_origins=["https://meet.example"])
    srv.start()
    try:
        async def run():
            with pytest.raises(InvalidStatus) as info:
                async with connect(_uri(srv), origin="http://evil.example"):
                    pass
            assert info.value.response.status_code == 403
            for origin in (f"http://127.0.0.1:{srv.port}", f"http://localhost:{srv.port}",
                           "https://meet.example"):
                async with connect(_uri(srv), origin=origin) as ws:
                    assert json.loads(await ws.recv())["type"] == "hello"
        asyncio.run(run())
    finally:
        srv.stop()


def test_unexpected_host_header_is_refused(server):
    key = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n" \
          "Sec-WebSocket-Version: 13\r\n"
    for path, extra in (("/", key), ("/index.html", "")):
        bad = exchange(server.port, f"GET {path} HTTP/1.1\r\nHost: attacker.example:{server.port}\r\n"
                                     f"{extra}\r\n".encode())
        assert status(bad) == 403
        good = exchange(server.port, f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
                                      f"{extra}\r\n".encode())
        assert status(good) in (101, 200)


def test_static_files_are_served_and_traversal_refused(server):
    def get(path):
        return exchange(server.port, f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n".encode())

    index = get("/")
    assert status(index) == 200 and b"text/html" in index and b"importmap" in index
    three = get("/node_modules/three/build/three.module.js")
    assert status(three) == 200 and b"text/javascript" in three
    for bad in ("/../realtime/outputs/ws.py", "/%2e%2e/%2e%2e/pyproject.toml", "/../../etc/passwd",
                "//etc/passwd", "/package-lock.json/..%2f..%2f..%2fpyproject.toml"):
        response = get(bad)
        assert status(response) == 404, bad
        assert b"websockets" not in response and b"root:" not in response


def test_without_the_viewer_libraries_every_name_of_the_page_says_why(viewer_dir):
    shutil.rmtree(viewer_dir / "node_modules")                     # a checkout before `make web`
    srv = WsServer("127.0.0.1", 0, hello=synthetic_hello(), static_dir=viewer_dir)
    srv.start()
    try:
        assert "make web" in srv.describe_viewer()
        for path in ("/", "/index.html", "/%69ndex.html", "/?token=x", "/index.html#top"):
            page = exchange(srv.port, f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n\r\n".encode())
            assert status(page) == 404 and b"The viewer is not available" in page, path
        script = exchange(srv.port, f"GET /js/stream.js HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n\r\n".encode())
        assert status(script) == 200                               # the rest of the folder is served
    finally:
        srv.stop()


def test_without_the_viewer_files_the_page_says_why_and_the_stream_still_works(tmp_path):
    srv = WsServer("127.0.0.1", 0, hello=synthetic_hello(), static_dir=tmp_path)   # as after `pip install`
    srv.start()
    try:
        assert srv.describe_viewer().startswith("viewer: not available: this install has no viewer page")
        assert srv.describe_viewer().endswith(f"the pose stream is at ws://127.0.0.1:{srv.port}/")
        page = exchange(srv.port, f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n\r\n".encode())
        assert status(page) == 404 and b"The viewer is not available" in page and b"pose stream" in page
        assert str(tmp_path).encode() not in page                   # no server path goes to the network

        async def hello():
            async with connect(srv.stream_url) as ws:
                return json.loads(await ws.recv())["type"]
        assert asyncio.run(hello()) == "hello"
    finally:
        srv.stop()


def test_oversized_client_message_closes_only_that_client(server):
    async def run():
        async with connect(_uri(server)) as good, connect(_uri(server)) as noisy:
            await good.recv(), await noisy.recv()
            await noisy.send("x" * 100_000)
            with pytest.raises(ConnectionClosed) as info:
                for _ in range(100):
                    await asyncio.wait_for(noisy.recv(), 5)
            assert info.value.rcvd.code == 1009
            await good.send(json.dumps({"type": "whatever"}))   # unknown messages are ignored
            server.publish(_pose(1))
            assert json.loads(await asyncio.wait_for(good.recv(), 5))["frame"] == 1
    asyncio.run(run())


def test_port_in_use_is_one_clear_sentence():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(UserError, match=f"port 127.0.0.1:{port} is in use") as info:
            WsServer("127.0.0.1", port, hello=synthetic_hello()).start()
        text = str(info.value)
        assert text.endswith(".") and ". " not in text and "\n" not in text  # one sentence


def test_publish_before_start_and_after_stop_is_harmless():
    srv = WsServer("127.0.0.1", 0, hello=synthetic_hello())
    srv.publish(_pose(0))
    srv.start()
    srv.stop()
    srv.publish(_pose(1))
    assert srv.client_count == 0


def test_at_stop_a_client_gets_the_last_messages_then_a_close_frame(viewer_dir):
    """The end of a run is not a lost connection: the last pose published reaches the client, then
    a close frame with 1001 (the stream ended); before, the connection was cut (no close frame)."""
    from websockets.exceptions import ConnectionClosedOK

    srv = WsServer("127.0.0.1", 0, hello=synthetic_hello(), static_dir=viewer_dir)
    srv.start()

    async def run():
        async with connect(f"ws://127.0.0.1:{srv.port}/") as ws:
            assert json.loads(await ws.recv())["type"] == "hello"
            for k in range(3):
                srv.publish(_pose(k))
            await asyncio.to_thread(srv.stop)
            got = []
            with pytest.raises(ConnectionClosedOK):
                while True:
                    got.append(json.loads(await ws.recv())["frame"])
            return got, ws.close_code, ws.close_reason
    got, code, reason = asyncio.run(run())
    assert got == [0, 1, 2] and code == 1001 and reason == "the pose stream ended"
