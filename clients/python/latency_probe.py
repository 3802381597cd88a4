#!/usr/bin/env python3
"""Measure how late poses arrive: arrival time - pts_ns (the capture time of the frame's audio).

    python clients/python/latency_probe.py --count 200 [--json]

Both clocks are CLOCK_MONOTONIC (Python's time.monotonic_ns on Linux), so this works on the machine
that runs `bodyformer live`. Also reports arrival - sent_ns (the WebSocket hop alone), the interval
between arrivals, and frames missing or out of order. Needs Python 3.10+ and `websockets`.

It stops after --count poses, after --seconds, when the server ends the stream, or on Ctrl-C; in
every case it prints the result of the poses measured so far (the JSON's "ended" says which:
"count", "seconds", "server closed", "connection lost" or "interrupted").
Exit status: 0 when it measured at least one pose and stopped at --count, at --seconds or because the
server closed the stream normally (a close frame; fewer poses than --count then); 1 when no pose was
measured, or the connection was lost (no close frame, or closed with an error code); 2 for a bad
option or a server that cannot be reached; 130 on Ctrl-C (after printing the partial result).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import time
from urllib.parse import urlsplit

DEFAULT_URL = "ws://127.0.0.1:8765/"
PROG = "latency_probe"


class UsageError(Exception):
    """A bad option: one sentence, exit status 2."""


def _say(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


def check_ws_url(url: str) -> str:
    """`url` if it is a ws:// or wss:// address with a host (and a valid port), else UsageError."""
    try:
        parts = urlsplit(url)
        parts.port                     # noqa: B018 - raises ValueError for a port out of range
    except ValueError as exc:
        raise UsageError(f"--url {url} is not a valid address ({exc}); give e.g. {DEFAULT_URL}") from None
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise UsageError(f"--url {url} is not a WebSocket address; give ws://HOST:PORT/ or wss://HOST:PORT/ "
                         f"(e.g. {DEFAULT_URL})")
    return url


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": None, "p95": None, "p99": None, "max": None}
    ordered = sorted(values)

    def pick(q: float) -> float:
        return round(ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))], 3)
    return {"p50": pick(0.5), "p95": pick(0.95), "p99": pick(0.99), "max": round(ordered[-1], 3)}


def summarize(arrivals: list[tuple[int, int, int, int]]) -> dict:
    """arrivals: (frame, pts_ns, sent_ns, arrival_ns) in arrival order."""
    frames = [a[0] for a in arrivals]
    out_of_order = sum(1 for a, b in zip(frames, frames[1:]) if b <= a)
    span = (max(frames) - min(frames) + 1) if frames else 0
    gaps = [(b[3] - a[3]) / 1e6 for a, b in zip(arrivals, arrivals[1:])]
    return {
        "poses": len(arrivals),
        "missing": max(0, span - len(set(frames))),
        "out_of_order": out_of_order,
        "latency_ms": percentiles([(a[3] - a[1]) / 1e6 for a in arrivals]),
        "transport_ms": percentiles([(a[3] - a[2]) / 1e6 for a in arrivals]),
        "interarrival_ms": percentiles(gaps),
    }


class ConnectError(Exception):
    """The server cannot be reached (the reason, in words)."""


async def probe(url: str, count: int, seconds: float | None, arrivals: list) -> str:
    """Fill `arrivals` (the caller's list, so Ctrl-C keeps what came) and say how it ended; raises
    ConnectError when it cannot connect."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, ConnectionClosedOK, InvalidHandshake, InvalidURI

    deadline = time.monotonic() + seconds if seconds else None
    try:
        ws = await connect(url, max_size=2**22)
    except (OSError, asyncio.TimeoutError) as exc:
        raise ConnectError(getattr(exc, "strerror", None) or str(exc) or "no answer in time") from None
    except (InvalidHandshake, InvalidURI) as exc:
        raise ConnectError(str(exc)) from None
    try:
        while len(arrivals) < count:
            timeout = None if deadline is None else deadline - time.monotonic()
            if timeout is not None and timeout <= 0:
                return "seconds"
            try:
                text = await asyncio.wait_for(ws.recv(), timeout)
            except asyncio.TimeoutError:
                return "seconds"
            except ConnectionClosed as exc:
                if isinstance(exc, ConnectionClosedOK):
                    why = f" ({exc.rcvd.reason})" if exc.rcvd is not None and exc.rcvd.reason else ""
                    _say(f"the server closed the stream{why} after {len(arrivals)} of {count} poses.")
                    return "server closed"
                if exc.rcvd is None:
                    _say(f"the connection to the server was lost (no close frame) after {len(arrivals)} "
                         f"of {count} poses.")
                else:
                    _say(f"the server closed the stream with an error (code {exc.rcvd.code}"
                         f"{': ' + exc.rcvd.reason if exc.rcvd.reason else ''}) after {len(arrivals)} "
                         f"of {count} poses.")
                return "connection lost"
            now = time.monotonic_ns()
            try:
                msg = json.loads(text)
            except (TypeError, ValueError):
                continue
            if isinstance(msg, dict) and msg.get("type") == "pose" and isinstance(msg.get("pts_ns"), int) \
                    and isinstance(msg.get("frame"), int):
                sent = msg.get("sent_ns")
                sent = sent if isinstance(sent, int) else msg["pts_ns"]
                arrivals.append((msg["frame"], msg["pts_ns"], sent, now))
        return "count"
    finally:
        try:
            await ws.close()
        except Exception:  # noqa: BLE001 - closing a connection that is gone already
            pass


def print_result(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result), flush=True)
        return
    lat, hop = result["latency_ms"], result["transport_ms"]
    print(f"{result['poses']} poses, {result['missing']} missing, {result['out_of_order']} out of order")
    if result["poses"]:
        print(f"capture -> arrival: p50 {lat['p50']} ms, p95 {lat['p95']} ms, p99 {lat['p99']} ms")
        print(f"send -> arrival:    p50 {hop['p50']} ms, p95 {hop['p95']} ms, p99 {hop['p99']} ms",
              flush=True)
    else:
        print("no pose with a pts_ns came, so there is no latency to report", flush=True)


def parse_args(argv: list[str] | None):
    parser = argparse.ArgumentParser(
        description="Report the delay between each pose's capture time (pts_ns) and its arrival, on this "
                    "machine's monotonic clock.",
        epilog="It prints what it measured however it stops (--count, --seconds, the server ending the "
               "stream, Ctrl-C). Exit status: 0 with poses measured and a normal stop (a server that closes "
               "the stream normally counts as one); 1 when no pose was measured or the connection was lost "
               "(no close frame, or an error code); 2 for a bad option or no server; 130 on Ctrl-C.")
    parser.add_argument("--url", default=DEFAULT_URL,
                        help=f"stream address, ws:// or wss:// (default {DEFAULT_URL})")
    parser.add_argument("--count", type=int, default=100, help="poses to measure, 1 or more (default 100)")
    parser.add_argument("--seconds", type=float, help="stop after this long even if fewer poses came")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    check_ws_url(args.url)
    if args.count < 1:
        raise UsageError(f"--count must be a whole number of poses, 1 or more, got {args.count}")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UsageError(f"--seconds must be a positive number of seconds, got {args.seconds:g}")
    return args


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
    except UsageError as exc:
        _say(f"error: {exc}.")
        return 2
    try:
        import websockets  # noqa: F401
    except ImportError:
        _say("error: needs the websockets package (pip install websockets).")
        return 2
    arrivals: list[tuple[int, int, int, int]] = []
    try:
        ended = asyncio.run(probe(args.url, args.count, args.seconds, arrivals))
    except ConnectError as exc:
        _say(f"error: cannot connect to {args.url}: {exc}.")
        return 2
    except KeyboardInterrupt:
        ended = "interrupted"
        _say(f"interrupted after {len(arrivals)} of {args.count} poses; the result so far:")
    result = summarize(arrivals)
    result["ended"] = ended
    try:
        print_result(result, args.json)
    except BrokenPipeError:                  # `latency_probe.py | head`: the reader is gone
        sys.stdout = open(os.devnull, "w")
    if ended == "interrupted":
        return 130
    return 0 if result["poses"] and ended != "connection lost" else 1


if __name__ == "__main__":
    sys.exit(main())
