"""The bench's viewers: healthy WebSocket clients, stalled ones (they finish the handshake and never
read) and a VMC receiver, all in one process of their own so that they do not take the server's GIL.

The parent (`Viewers`) and the child (`viewer_process`) talk over a pipe: the child binds the VMC port
and says {"vmc_bound"}, the parent answers {"port"} once its server listens, the child connects and says
{"connected", "stalled"}, and when the server closes (or {"stop"} comes, or max_s passes) it sends each
client's frames, one-way latencies and arrival times (CLOCK_MONOTONIC ns, shared by both processes).
"""
from __future__ import annotations

import base64
import json
import os
import socket
import threading
import time

from bodyformer.model.errors import UserError
from bodyformer.realtime.process_stats import cpu_time_s

CLIENT_CONNECT_TIMEOUT_S = 30.0
STALL_RCVBUF_BYTES = 4096        # the stalled viewer's receive buffer, so backpressure shows soon


def pose_fields(text: str) -> tuple[int, int] | None:
    """(frame, pts_ns) of a pose message without parsing all of it (the key order is fixed)."""
    if not text.startswith('{"type":"pose"'):
        return None
    try:
        i = text.index('"frame":') + 8
        frame = int(text[i:text.index(",", i)])
        j = text.index('"pts_ns":', i) + 9
        pts_ns = int(text[j:text.index(",", j)])
    except ValueError:
        msg = json.loads(text)
        return int(msg["frame"]), int(msg["pts_ns"])
    return frame, pts_ns


def viewer_process(conn, n_clients: int, n_stalled: int, vmc_port: int | None, max_s: float) -> None:
    """Child process: waits for the server's port on `conn`, runs the viewers and a VMC receiver,
    sends back per-client arrays when the server closes (or max_s passes)."""
    import asyncio

    vmc = {"datagrams": 0, "bytes": 0, "max_bytes": 0}
    stop = threading.Event()
    if vmc_port:
        usock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        usock.bind(("127.0.0.1", vmc_port))
        usock.settimeout(0.2)

        def vmc_loop():
            while not stop.is_set():
                try:
                    data = usock.recv(65536)
                except socket.timeout:
                    continue
                except OSError:
                    return
                vmc["datagrams"] += 1
                vmc["bytes"] += len(data)
                vmc["max_bytes"] = max(vmc["max_bytes"], len(data))

        threading.Thread(target=vmc_loop, daemon=True).start()
    conn.send({"vmc_bound": True})
    msg = conn.recv()
    if msg.get("stop"):
        return
    port = int(msg["port"])

    async def healthy(i: int, out: dict, ready: asyncio.Event):
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed

        frames, lat_ns, arr_ns = [], [], []
        out[i] = {"frames": frames, "latency_ns": lat_ns, "arrival_ns": arr_ns, "closed_ns": None,
                  "error": None}
        try:
            async with connect(f"ws://127.0.0.1:{port}/", compression=None, max_size=2 ** 22,
                               open_timeout=CLIENT_CONNECT_TIMEOUT_S, ping_interval=None) as ws:
                ready.set()
                async for text in ws:
                    now = time.monotonic_ns()
                    got = pose_fields(text) if isinstance(text, str) else None
                    if got is not None:
                        frames.append(got[0])
                        lat_ns.append(now - got[1])
                        arr_ns.append(now)
        except ConnectionClosed:
            pass
        except Exception as exc:  # noqa: BLE001 - reported, the bench goes on
            out[i]["error"] = f"{type(exc).__name__}: {exc}"
            ready.set()
        out[i]["closed_ns"] = time.monotonic_ns()

    def stalled_connect() -> tuple[socket.socket, dict]:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, STALL_RCVBUF_BYTES)
        s.settimeout(CLIENT_CONNECT_TIMEOUT_S)
        s.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()     # RFC 6455: 16 random bytes, base64
        s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                   f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                   ).encode())
        head = b""
        while b"\r\n\r\n" not in head:          # read the handshake answer only, then never again
            b = s.recv(1)
            if not b:
                break
            head += b
        ok = head.startswith(b"HTTP/1.1 101")
        return s, {"local_port": s.getsockname()[1], "handshake_ok": ok,
                   "handshake_ns": time.monotonic_ns(), "closed_ns": None}

    def tcp_state(s: socket.socket) -> int:
        return s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 8)[0]    # 1 = ESTABLISHED

    async def main():
        out: dict = {}
        readies = [asyncio.Event() for _ in range(n_clients)]
        tasks = [asyncio.create_task(healthy(i, out, readies[i])) for i in range(n_clients)]
        await asyncio.wait_for(asyncio.gather(*(r.wait() for r in readies)), CLIENT_CONNECT_TIMEOUT_S)
        stalled = [stalled_connect() for _ in range(n_stalled)]
        conn.send({"connected": n_clients, "stalled": [info for _, info in stalled]})
        deadline = time.monotonic() + max_s
        while time.monotonic() < deadline and not all(t.done() for t in tasks):
            for s, info in stalled:
                if info["closed_ns"] is None and tcp_state(s) != 1:
                    info["closed_ns"] = time.monotonic_ns()
            if conn.poll():
                if conn.recv().get("stop"):
                    break
            await asyncio.sleep(0.05)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for s, _ in stalled:
            s.close()
        return out, [info for _, info in stalled]

    try:
        clients, stalled = asyncio.run(main())
        stop.set()
        conn.send({"clients": [clients[i] for i in sorted(clients)], "stalled": stalled, "vmc": vmc,
                   "cpu_s": cpu_time_s()})
    except Exception as exc:  # noqa: BLE001 - the parent reports it
        conn.send({"error": f"{type(exc).__name__}: {exc}"})


class Viewers:
    """The viewer process from the parent's side."""

    def __init__(self, n_clients: int, n_stalled: int, vmc_port: int | None, max_s: float):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=viewer_process, args=(child, n_clients, n_stalled, vmc_port, max_s),
                                name="bench-viewers", daemon=True)
        self.proc.start()
        self.n_clients = n_clients
        self.connected: dict | None = None

    def _recv(self, timeout_s: float) -> dict:
        if not self.conn.poll(timeout_s):
            raise UserError("the bench's viewer process did not answer in time")
        msg = self.conn.recv()
        if "error" in msg:
            raise UserError(f"the bench's viewer process failed: {msg['error']}")
        return msg

    def wait_bound(self) -> None:
        self._recv(60.0)

    def connect(self, port: int) -> dict:
        self.conn.send({"port": port})
        self.connected = self._recv(CLIENT_CONNECT_TIMEOUT_S + 10)
        return self.connected

    def results(self, timeout_s: float = 30.0) -> dict:
        try:
            return self._recv(timeout_s)
        finally:
            self.close()

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                self.conn.send({"stop": True})
            except OSError:
                pass
            self.proc.join(5)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(2)
