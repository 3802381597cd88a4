#!/usr/bin/env python3
"""Subscribe to the BodyFormer Live WebSocket stream: print it, record it to JSONL, and/or to BVH.

    python clients/python/subscriber.py                          # one JSON line per message to stdout
    python clients/python/subscriber.py --jsonl rec.jsonl --bvh rec.bvh --seconds 30 --quiet

Knows only the wire format (docs/clients.md): hello (skeleton: joint name, parent name, offset in
metres, humanoid name), then pose messages with skeleton-local quaternions (x, y, z, w) in hello's
joint order and the root joint's position in metres. The BVH uses the hello skeleton: every joint gets
`Zrotation Xrotation Yrotation` (R = Rz @ Rx @ Ry, degrees), the root also `Xposition Yposition
Zposition`; lengths in centimetres (--bvh-scale); frame time 1/fps. The BVH is written to a temporary
file and renamed into place at the end, so a file at that path is always complete.
Needs only Python 3.10+ and `websockets` (>= 13).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_URL = "ws://127.0.0.1:8765/"


def quat_to_zxy_degrees(q) -> tuple[float, float, float]:
    """Angles (z, x, y) in degrees with R(q) = Rz(z) @ Rx(x) @ Ry(y); q = (x, y, z, w)."""
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    r01 = 2 * (x * y - z * w)
    r11 = 1 - 2 * (x * x + z * z)
    r20 = 2 * (x * z - y * w)
    r21 = 2 * (y * z + x * w)
    r22 = 1 - 2 * (x * x + y * y)
    ax = math.asin(max(-1.0, min(1.0, r21)))
    ay = math.atan2(-r20, r22)
    az = math.atan2(-r01, r11)
    return math.degrees(az), math.degrees(ax), math.degrees(ay)


class BvhWriter:
    """Collects pose messages and writes a BVH of the hello skeleton."""

    def __init__(self, path: Path, hello: dict, scale: float = 100.0):
        self.path, self.scale = Path(path), float(scale)
        self.joints = hello["skeleton"]["joints"]
        self.fps = float(hello.get("fps", 20))
        self.frames: list[str] = []

    def add(self, pose: dict) -> None:
        rot = pose["rot"]
        if len(rot) != len(self.joints):
            return
        values = [v * self.scale for v in pose.get("root") or self.joints[0]["offset"]]
        for q in rot:
            values.extend(quat_to_zxy_degrees(q))
        self.frames.append(" ".join(f"{v:.6f}" for v in values))

    def hierarchy(self) -> list[str]:
        children: dict[str | None, list[int]] = {}
        for i, joint in enumerate(self.joints):
            parent = joint["parent"]
            if isinstance(parent, int):
                parent = self.joints[parent]["name"]
            children.setdefault(parent, []).append(i)
        lines: list[str] = []

        def emit(i: int, depth: int) -> None:
            pad = "\t" * depth
            joint = self.joints[i]
            offset = " ".join(f"{v * self.scale:.6f}" for v in joint["offset"])
            lines.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {joint['name']}")
            lines.append(f"{pad}{{")
            lines.append(f"{pad}\tOFFSET {offset}")
            channels = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if depth == 0 \
                else "3 Zrotation Xrotation Yrotation"
            lines.append(f"{pad}\tCHANNELS {channels}")
            kids = children.get(joint["name"], [])
            for k in kids:
                emit(k, depth + 1)
            if not kids:
                lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET 0.0 0.0 0.0", f"{pad}\t}}"])
            lines.append(f"{pad}}}")

        emit(children[None][0], 0)
        return lines

    def close(self) -> None:
        text = "\n".join(["HIERARCHY", *self.hierarchy(), "MOTION", f"Frames: {len(self.frames)}",
                          f"Frame Time: {1.0 / self.fps:.8f}", *self.frames]) + "\n"
        # a temporary file of its own beside the target (two recorders never share one), renamed over it
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        try:
            mask = os.umask(0o022)
            os.umask(mask)
            try:
                os.fchmod(fd, 0o666 & ~mask)       # the mode open() gives, not mkstemp's 0600
            except OSError:                        # a filesystem without modes (vfat)
                pass
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, self.path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise


def summary_line(msg: dict) -> str:
    kind = msg.get("type")
    if kind == "hello":
        return f"hello: {len(msg['skeleton']['joints'])} joints at {msg.get('fps')} fps, config {msg.get('config')}"
    if kind == "pose":
        return f"pose {msg['frame']}: mode {msg.get('mode')}, {len(msg.get('humanoid') or {})} humanoid bones"
    if kind == "stats":
        return f"stats: latency p50 {msg['latency_ms']['p50']} ms, underruns {msg.get('underruns')}"
    if kind == "words":
        return "words: " + " ".join(w["w"] for w in msg.get("words", []))
    return f"{kind}: (unknown type, ignored)"


async def subscribe(args) -> int:
    from websockets.asyncio.client import connect

    jsonl = open(args.jsonl, "w", encoding="utf-8") if args.jsonl else None
    bvh: BvhWriter | None = None
    poses = 0
    deadline = time.monotonic() + args.seconds if args.seconds else None
    try:
        async with connect(args.url, max_size=2**22) as ws:
            while True:
                timeout = None if deadline is None else deadline - time.monotonic()
                if timeout is not None and timeout <= 0:
                    break
                try:
                    text = await asyncio.wait_for(ws.recv(), timeout)
                except asyncio.TimeoutError:
                    break
                try:
                    msg = json.loads(text)
                except (TypeError, json.JSONDecodeError):
                    print("subscriber: skipped a message that is not JSON", file=sys.stderr)
                    continue
                if jsonl:
                    jsonl.write(json.dumps(msg, separators=(",", ":")) + "\n")
                    jsonl.flush()
                if not args.quiet:
                    print(summary_line(msg) if args.summary else json.dumps(msg), flush=True)
                if msg.get("type") == "hello" and args.bvh:
                    if bvh is not None and bvh.frames:
                        bvh.close()
                    bvh = BvhWriter(args.bvh, msg, args.bvh_scale)
                elif msg.get("type") == "pose":
                    poses += 1
                    if bvh is not None:
                        bvh.add(msg)
                    if args.count and poses >= args.count:
                        break
    except OSError as exc:
        print(f"subscriber: error: cannot connect to {args.url}: {exc.strerror or exc}.", file=sys.stderr)
        return 2
    finally:
        if jsonl:
            jsonl.close()
        if bvh is not None:
            bvh.close()
    print(f"subscriber: {poses} poses", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Print or record the BodyFormer Live WebSocket stream.")
    parser.add_argument("--url", default=DEFAULT_URL, help=f"stream address (default {DEFAULT_URL})")
    parser.add_argument("--jsonl", type=Path, help="write every message, one JSON object a line")
    parser.add_argument("--bvh", type=Path, help="write the poses as BVH on the hello skeleton")
    parser.add_argument("--bvh-scale", type=float, default=100.0,
                        help="BVH length units per metre (default 100: centimetres)")
    parser.add_argument("--count", type=int, help="stop after this many poses")
    parser.add_argument("--seconds", type=float, help="stop after this many seconds")
    parser.add_argument("--summary", action="store_true", help="print one short line per message")
    parser.add_argument("--quiet", action="store_true", help="print nothing per message")
    args = parser.parse_args(argv)
    try:
        return asyncio.run(subscribe(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
