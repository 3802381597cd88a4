"""Fuzzing the WebSocket + HTTP server (realtime/outputs/ws.py) on real sockets on 127.0.0.1.

A server streams poses to a healthy client the whole time while hypothesis throws at it:
- WebSocket clients that send junk (text, JSON of any shape, binary, messages over the size limit);
- raw HTTP requests and WebSocket handshakes with random methods, paths (percent-encodings, `..`,
  absolute paths and URLs, backslashes, NUL, non-ASCII), Host, Origin, token and upgrade headers.
The server must answer each with a status (or close), serve 200 only for regular files below its
static folder (the secret file beside it and a symlink out never leak), never accept a request
without the access token, and the healthy client must keep receiving poses in order.
"""
from __future__ import annotations

import json
import os
import threading
import urllib.parse

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bodyformer.realtime.outputs.ws import WsServer, make_hello_message, make_pose_message
from raw_http import exchange
from test_fuzz_common import COUNTS, fuzz_settings, write_report

TOKEN = "s3cret-token"
SECRET = b"TOP-SECRET-CONTENT-beside-the-static-folder"


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    write_report()


def _hello():
    return make_hello_message([{"name": "Hips", "parent": None, "offset": [0, 0.9, 0], "humanoid": "hips"},
                               {"name": "Head", "parent": "Hips", "offset": [0, 0.5, 0], "humanoid": "head"}])


class Streaming:
    """A WsServer publishing a pose every 5 ms, and a healthy client reading them."""

    def __init__(self, static_dir, token=None):
        self.server = WsServer("127.0.0.1", 0, hello=_hello(), static_dir=static_dir, token=token,
                               evict_after_s=2.0, ping_interval_s=0.5)
        self.token = token
        self.frames: list[int] = []
        self._stop = threading.Event()
        self.client_error = None

    def __enter__(self):
        self.server.start()
        self._pub = threading.Thread(target=self._publish, daemon=True)
        self._pub.start()
        self._rx = threading.Thread(target=self._receive, daemon=True)
        self._rx.start()
        return self

    def _publish(self):
        frame = 0
        while not self._stop.wait(0.005):
            self.server.publish(make_pose_message(frame, 0, 1, "NS", [0, 0.9, 0], [[0, 0, 0, 1]] * 2))
            frame += 1

    def _receive(self):
        import websockets.sync.client

        query = f"?token={self.token}" if self.token else ""
        try:
            with websockets.sync.client.connect(f"ws://127.0.0.1:{self.server.port}/{query}") as ws:
                while not self._stop.is_set():
                    try:
                        m = json.loads(ws.recv(timeout=0.5))
                    except TimeoutError:
                        continue
                    if m["type"] == "pose":
                        self.frames.append(m["frame"])
        except Exception as exc:  # noqa: BLE001 - reported by check_healthy
            if not self._stop.is_set():
                self.client_error = exc

    def check_healthy(self, min_new: int = 1):
        start = len(self.frames)
        deadline = threading.Event()
        for _ in range(100):      # wait (bounded) until new poses arrive after the fuzzing
            if len(self.frames) >= start + min_new:
                break
            deadline.wait(0.05)
        assert self.client_error is None, f"the healthy client was hurt: {self.client_error!r}"
        assert len(self.frames) >= start + min_new, "the healthy client stopped receiving poses"
        assert self.frames == sorted(set(self.frames)), "poses out of order or repeated"

    def __exit__(self, *exc):
        self._stop.set()
        self._pub.join(2)
        self._rx.join(3)
        self.server.stop()


@pytest.fixture(scope="module")
def static_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzzweb")
    web = root / "web"
    (web / "js").mkdir(parents=True)
    (web / "index.html").write_text("<!doctype html><title>viewer</title>")
    (web / "js" / "main.js").write_text("export const x = 1;")
    (root / "secret.js").write_bytes(SECRET)
    (root / "secret.html").write_bytes(SECRET)
    os.symlink(root / "secret.js", web / "js" / "link.js")
    os.symlink(root, web / "up")
    return web


# ---------------------------------------------------------------- WebSocket messages

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)
client_messages = st.one_of(
    json_values.map(json.dumps),
    st.fixed_dictionaries({"type": st.sampled_from(["hello", "pose", "stats", "words", "subscribe", "x"])},
                          optional={"frame": st.integers(), "token": st.text(max_size=10)}).map(json.dumps),
    st.text(max_size=200),
    st.binary(max_size=200),
    st.integers(4000, 9000).map(lambda n: "x" * n),        # around and over the 4 KiB limit
)


# The server's keepalive pings draw their payload from the global `random` (websockets'
# connection.py) on its own thread; when one falls inside a draw, hypothesis takes it for the
# strategy's and warns. The strategies here use only hypothesis's own draws.
server_pings_use_random = pytest.mark.filterwarnings(
    "ignore:Do not use the `random` module inside strategies:hypothesis.errors.HypothesisDeprecationWarning")


@server_pings_use_random
def test_junk_from_websocket_clients_does_not_hurt_others(static_dir):
    import websockets.sync.client
    from websockets.exceptions import ConnectionClosed, InvalidHandshake

    with Streaming(static_dir) as s:
        uri = f"ws://127.0.0.1:{s.server.port}/"

        @fuzz_settings(60, long_examples=10_000)
        @given(st.lists(client_messages, min_size=1, max_size=6))
        def run(messages):
            COUNTS["ws_handshakes"] += 1
            try:
                with websockets.sync.client.connect(uri, open_timeout=5, close_timeout=1) as ws:
                    for m in messages:
                        COUNTS["ws_messages"] += 1
                        ws.send(m)
                    ws.recv(timeout=5)      # the server still talks to this client (or closed it)
            except (ConnectionClosed, TimeoutError):
                pass
            except InvalidHandshake as exc:
                pytest.fail(f"a plain handshake was refused: {exc}")
        run()
        s.check_healthy(min_new=5)


# ---------------------------------------------------------------- HTTP paths and handshakes

segments = st.one_of(
    st.sampled_from(["", ".", "..", "...", "js", "main.js", "index.html", "link.js", "up", "secret.js",
                     "secret.html", "%2e%2e", "%2E%2E", "%252e%252e", "..%2f..", "..%5c..", "%00", "\\..",
                     "web", "etc", "passwd", "~", ".git", "C:", "%c0%ae%c0%ae", "\u2025", "é.js", "a?b", "#"]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=8).map(
        lambda t: urllib.parse.quote(t, safe="")),
)
structured_paths = st.lists(segments, max_size=6).map(lambda parts: "/" + "/".join(parts))
paths = st.one_of(
    structured_paths, structured_paths, structured_paths,
    st.sampled_from(["*", "http://127.0.0.1/index.html", "//etc/passwd", "/../secret.js", "/up/secret.js",
                     "/js/link.js", "/%2e%2e/secret.js", "/index.html/..", "/" + "a" * 5000]),
    st.text(max_size=40),
)


@st.composite
def requests(draw, port):
    method = draw(st.sampled_from(["GET"] * 12 + ["POST", "HEAD", "PUT", "OPTIONS", "get", "BREW", ""]))
    path = draw(paths)
    auth = draw(st.sampled_from(["query", "header", "cookie", "none", "wrong"]))
    if auth == "query":
        path += ("&" if "?" in path else "?") + f"token={TOKEN}"
    elif auth == "wrong":
        path += "?token=" + draw(st.text(max_size=12).map(lambda t: urllib.parse.quote(t, safe="")))
    host = draw(st.sampled_from([f"127.0.0.1:{port}", f"localhost:{port}", "evil.example", f"evil.example:{port}",
                                 f"127.0.0.1:{port + 1}", "", "[::1]:1", "a@b:1", f"127.0.0.1:{port}/x"]))
    headers = [f"Host: {host}"] if draw(st.integers(0, 9)) else []
    if auth == "header":
        headers.append(draw(st.sampled_from([f"Authorization: Bearer {TOKEN}", f"X-Bodyformer-Token: {TOKEN}"])))
    if auth == "cookie":
        headers.append(f"Cookie: a=b; bodyformer_token={TOKEN}")
    if draw(st.booleans()):
        headers += ["Upgrade: websocket", "Connection: Upgrade", "Sec-WebSocket-Version: 13",
                    "Sec-WebSocket-Key: " + draw(st.sampled_from(["dGhlIHNhbXBsZSBub25jZQ==", "junk", ""]))]
        origin = draw(st.sampled_from([None, f"http://127.0.0.1:{port}", "http://evil.example", "null", "file://"]))
        if origin:
            headers.append(f"Origin: {origin}")
    printable = st.characters(min_codepoint=33, max_codepoint=126, blacklist_characters=":")
    if draw(st.integers(0, 9)) == 0:     # now and then a line that is not a header at all
        headers.append(draw(st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=30)))
    tchar = st.sampled_from("abcXYZ019-_.!#$%&'*+^`|~")
    headers += [f"X-{k}: {v}" for k, v in draw(st.lists(st.tuples(st.text(tchar, min_size=1, max_size=8),
                                                                  st.text(printable, max_size=20)), max_size=2))]
    line = f"{method} {path} HTTP/1.1"
    return (line + "\r\n" + "\r\n".join(headers) + "\r\n\r\n").encode("utf-8", "surrogateescape"), auth


@server_pings_use_random
def test_random_requests_get_a_status_and_serve_only_static_files(static_dir):
    allowed = {p.resolve(): p.read_bytes() for p in static_dir.rglob("*") if p.is_file() and not p.is_symlink()}
    with Streaming(static_dir, token=TOKEN) as s:
        port = s.server.port

        @fuzz_settings(120, long_examples=10_000)
        @given(st.data())
        def run(data):
            request, auth = data.draw(requests(port))
            COUNTS["http_requests"] += 1
            response = exchange(port, request, timeout_s=5.0, half_close=data.draw(st.integers(0, 9)) == 0)
            assert SECRET not in response
            if not response:
                COUNTS["http_closed_without_answer"] += 1
                return                                   # a request that is not HTTP: closed
            assert response.startswith(b"HTTP/1.1 "), response[:80]
            status = int(response.split(b" ", 2)[1])
            COUNTS[f"http_status_{status}"] += 1
            assert status in (101, 200, 400, 401, 403, 404, 405, 426, 500) or 400 <= status < 600, status
            assert status != 500, response[:300]
            if status in (101, 200):
                assert auth in ("query", "header", "cookie"), "served without the token"
            if status == 200:
                body = response.split(b"\r\n\r\n", 1)[1]
                assert body in allowed.values(), body[:80]
        run()
        s.check_healthy(min_new=5)
