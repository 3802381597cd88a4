"""Raw HTTP over a real socket to a test server on 127.0.0.1: what a browser or an attacker sends."""
from __future__ import annotations

import socket


def exchange(port: int, request: bytes, timeout_s: float = 10.0, half_close: bool = False) -> bytes:
    """Send a raw request; the response up to the server's close (or the headers of a 101)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        try:
            sock.sendall(request)
            if half_close:
                sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        chunks = []
        while True:
            try:
                data = sock.recv(65536)
            except (socket.timeout, ConnectionResetError):
                break
            if not data:
                break
            chunks.append(data)
            got = b"".join(chunks)
            if got.startswith(b"HTTP/1.1 101 ") and b"\r\n\r\n" in got:
                break                                    # an open WebSocket: enough seen
    return b"".join(chunks)


def status(response: bytes) -> int:
    """The status code of a raw HTTP response."""
    assert response.startswith(b"HTTP/1.1 "), response[:100]
    return int(response.split(b" ", 2)[1])
