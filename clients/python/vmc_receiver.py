#!/usr/bin/env python3
"""Listen like a VMC app (a Marionette) and show what arrives: bones, their rate, packet sizes.

    python clients/python/vmc_receiver.py [--host 127.0.0.1] [--port 39539] [--seconds 10] [--json]

OSC over UDP is parsed here, datagram by datagram, with no dispatcher: a bundle's timetag is read
and ignored (python-osc's dispatcher would sleep until it), and every datagram is untrusted: one that
does not parse is counted as bad and dropped, never fatal. Reports, every --interval seconds and at the
end: datagrams and bytes (min / max sizes, how many exceed 1,472 bytes), frames (/VMC/Ext/T or
/VMC/Ext/OK) per second, each /VMC/Ext/Bone/Pos bone name with its count, and quaternions that are
not unit length or messages whose arguments are not the VMC types ("no datagrams yet" while nothing
has come). Exit status 0 at the end of --seconds or on Ctrl-C (after the last report), 2 for a bad
option (--port outside 1-65535, --interval or --seconds not above 0) or a port it cannot listen on.
Needs only Python 3.10+.
"""
from __future__ import annotations

import argparse
import errno
import json
import math
import socket
import struct
import sys
import time
from collections import Counter

DEFAULT_PORT = 39539
MAX_SAFE_DATAGRAM_BYTES = 1472
MAX_BUNDLE_DEPTH = 8


class OscError(ValueError):
    """A datagram that is not valid OSC."""


def _string(data: bytes, pos: int) -> tuple[str, int]:
    end = data.find(b"\x00", pos)
    if end < 0:
        raise OscError("unterminated string")
    text = data[pos:end].decode("utf-8", errors="strict")
    return text, (end + 4) & ~3


def _message(data: bytes) -> tuple[str, list]:
    address, pos = _string(data, 0)
    if not address.startswith("/"):
        raise OscError(f"address {address[:40]!r} does not start with '/'")
    if pos >= len(data):
        return address, []             # old-style message without a type tag
    tags, pos = _string(data, pos)
    if not tags.startswith(","):
        raise OscError("type tag string does not start with ','")
    args: list = []
    for tag in tags[1:]:
        if tag in "if":
            if pos + 4 > len(data):
                raise OscError("argument runs past the end")
            args.append(struct.unpack_from(">i" if tag == "i" else ">f", data, pos)[0])
            pos += 4
        elif tag in "hdt":
            if pos + 8 > len(data):
                raise OscError("argument runs past the end")
            args.append(struct.unpack_from({"h": ">q", "d": ">d", "t": ">Q"}[tag], data, pos)[0])
            pos += 8
        elif tag in "sS":
            text, pos = _string(data, pos)
            args.append(text)
        elif tag == "b":
            if pos + 4 > len(data):
                raise OscError("blob size runs past the end")
            (size,) = struct.unpack_from(">i", data, pos)
            if size < 0 or pos + 4 + size > len(data):
                raise OscError("blob runs past the end")
            args.append(data[pos + 4:pos + 4 + size])
            pos += 4 + ((size + 3) & ~3)
        elif tag in "TFNI":
            args.append({"T": True, "F": False, "N": None, "I": math.inf}[tag])
        else:
            raise OscError(f"unknown type tag {tag!r}")
        if pos > len(data):
            raise OscError("argument runs past the end")
    return address, args


def parse_osc_packet(data: bytes, depth: int = 0) -> list[tuple[str, list]]:
    """The messages in one datagram (a message, or a bundle of them, nested), timetags ignored."""
    if depth > MAX_BUNDLE_DEPTH:
        raise OscError("bundles nested too deep")
    if len(data) % 4:
        raise OscError("size is not a multiple of 4")
    if data.startswith(b"#bundle\x00"):
        if len(data) < 16:
            raise OscError("bundle shorter than its header")
        pos, out = 16, []              # 8 bytes "#bundle\0", 8 bytes timetag (ignored)
        while pos < len(data):
            if pos + 4 > len(data):
                raise OscError("bundle element size runs past the end")
            (size,) = struct.unpack_from(">i", data, pos)
            if size <= 0 or size % 4 or pos + 4 + size > len(data):
                raise OscError("bad bundle element size")
            out += parse_osc_packet(data[pos + 4:pos + 4 + size], depth + 1)
            pos += 4 + size
        return out
    try:
        return [_message(data)]
    except UnicodeDecodeError as exc:
        raise OscError("string is not UTF-8") from exc


class VmcStats:
    """What a VMC receiver saw: pure bookkeeping, fed one datagram at a time."""

    def __init__(self):
        self.datagrams = self.bad_datagrams = self.bytes = 0
        self.sizes_min, self.sizes_max, self.oversized = None, 0, 0
        self.frames = 0
        self.addresses: Counter[str] = Counter()
        self.bones: Counter[str] = Counter()
        self.bad_types = 0
        self.non_unit_quaternions = 0
        self.root_seen = 0
        self.first_s: float | None = None
        self.last_s: float | None = None
        self.errors: Counter[str] = Counter()

    def feed(self, data: bytes, now_s: float) -> None:
        self.datagrams += 1
        self.bytes += len(data)
        self.sizes_min = len(data) if self.sizes_min is None else min(self.sizes_min, len(data))
        self.sizes_max = max(self.sizes_max, len(data))
        self.oversized += len(data) > MAX_SAFE_DATAGRAM_BYTES
        self.first_s = now_s if self.first_s is None else self.first_s
        self.last_s = now_s
        try:
            messages = parse_osc_packet(data)
        except (OscError, struct.error) as exc:
            self.bad_datagrams += 1
            self.errors[str(exc)] += 1
            return
        has_t = any(a == "/VMC/Ext/T" for a, _ in messages)
        for address, args in messages:
            self.addresses[address] += 1
            if address in ("/VMC/Ext/Bone/Pos", "/VMC/Ext/Root/Pos"):
                if len(args) != 8 or not isinstance(args[0], str) or \
                        not all(isinstance(v, float) for v in args[1:]):
                    self.bad_types += 1
                    continue
                if address == "/VMC/Ext/Bone/Pos":
                    self.bones[args[0]] += 1
                else:
                    self.root_seen += 1
                if abs(math.sqrt(sum(v * v for v in args[4:8])) - 1.0) > 1e-3:
                    self.non_unit_quaternions += 1
            elif address == "/VMC/Ext/T":
                self.frames += 1
            elif address == "/VMC/Ext/OK" and not has_t:
                self.frames += 1

    def summary(self) -> dict:
        span = (self.last_s - self.first_s) if self.first_s is not None else 0.0
        return {
            "datagrams": self.datagrams, "bad_datagrams": self.bad_datagrams,
            "bytes": self.bytes, "size_min": self.sizes_min, "size_max": self.sizes_max,
            "oversized_datagrams": self.oversized,
            "frames": self.frames, "frames_per_s": round((self.frames - 1) / span, 2) if span > 0 else None,
            "root_messages": self.root_seen,
            "bones": dict(sorted(self.bones.items())), "addresses": dict(sorted(self.addresses.items())),
            "bad_argument_types": self.bad_types, "non_unit_quaternions": self.non_unit_quaternions,
            "errors": dict(self.errors.most_common(5)),
        }


def print_report(summary: dict, out=sys.stdout, final: bool = False) -> None:
    if not summary["datagrams"]:
        print("no datagrams received" if final else "no datagrams yet", file=out, flush=True)
        return
    rate = summary["frames_per_s"]
    print(f"{summary['datagrams']} datagrams ({summary['bad_datagrams']} bad), sizes "
          f"{summary['size_min']}-{summary['size_max']} B ({summary['oversized_datagrams']} over "
          f"{MAX_SAFE_DATAGRAM_BYTES} B), {summary['frames']} frames"
          f"{f' at {rate} /s' if rate else ''}", file=out)
    if summary["bones"]:
        print(f"  {len(summary['bones'])} bones: " +
              ", ".join(f"{name} ×{n}" for name, n in summary["bones"].items()), file=out)
    if summary["bad_argument_types"] or summary["non_unit_quaternions"]:
        print(f"  {summary['bad_argument_types']} messages with wrong argument types, "
              f"{summary['non_unit_quaternions']} non-unit quaternions", file=out)
    out.flush()


class UsageError(Exception):
    """A bad option: one sentence, exit status 2."""


def parse_args(argv: list[str] | None):
    parser = argparse.ArgumentParser(description="Receive VMC (OSC over UDP) like a VMC app and report "
                                                 "which bones arrive, how often, and packet sizes.",
                                     epilog="Exit status: 0 at the end of --seconds or on Ctrl-C (the last "
                                            "report is printed); 2 for a bad option or a port it cannot "
                                            "listen on.")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"UDP port, 1 to 65535 (default {DEFAULT_PORT})")
    parser.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    parser.add_argument("--interval", type=float, default=2.0,
                        help="seconds between reports, above 0 (default 2)")
    parser.add_argument("--json", action="store_true", help="print only a JSON summary at the end")
    args = parser.parse_args(argv)
    if not 1 <= args.port <= 65535:
        raise UsageError(f"--port must be a UDP port from 1 to 65535, got {args.port}")
    if not (math.isfinite(args.interval) and args.interval > 0):
        raise UsageError(f"--interval must be a positive number of seconds, got {args.interval:g}")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UsageError(f"--seconds must be a positive number of seconds, got {args.seconds:g}")
    return args


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
    except UsageError as exc:
        print(f"vmc_receiver: error: {exc}.", file=sys.stderr)
        return 2
    sock = None
    try:
        sock = socket.socket(socket.AF_INET6 if ":" in args.host else socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((args.host, args.port))
    except OSError as exc:
        if sock is not None:
            sock.close()
        hint = " (is a VMC app already using it?)" if exc.errno == errno.EADDRINUSE else ""
        print(f"vmc_receiver: error: cannot listen on {args.host}:{args.port}: {exc.strerror or exc}"
              f"{hint}.", file=sys.stderr)
        return 2
    print(f"listening on udp://{args.host}:{args.port}", file=sys.stderr, flush=True)
    stats = VmcStats()
    start = time.monotonic()
    next_report = start + args.interval
    try:
        while True:
            now = time.monotonic()
            if args.seconds is not None and now - start >= args.seconds:
                break
            wait = next_report - now
            if args.seconds is not None:
                wait = min(wait, start + args.seconds - now)
            sock.settimeout(min(1.0, max(0.01, wait)))
            try:
                data = sock.recv(65535)
            except socket.timeout:
                data = None
            if data is not None:
                stats.feed(data, time.monotonic())
            if not args.json and time.monotonic() >= next_report:
                print_report(stats.summary())
                next_report += args.interval
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    if args.json:
        print(json.dumps(stats.summary()))
    else:
        print_report(stats.summary(), final=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
