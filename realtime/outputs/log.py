"""`--log OUT.jsonl`: one JSON object per output frame, every line complete.

Each record is written with a single ``os.write`` of a whole line to a file opened for appending,
so the file is flushed line by line and a crash can leave no half line. Fields (the contract,
shared with ``bench``):

    {"frame": k, "pts_ns": ..., "sent_ns": ..., "latency_ms": (sent_ns - pts_ns) / 1e6,
     "mode": "NS|SS|LS", "underrun": false, ...extra fields given by the caller}

Times are CLOCK_MONOTONIC nanoseconds (integers); ``latency_ms`` is rounded to microseconds.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from bodyformer.model.errors import UserError


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"cannot log {type(v).__name__}")


def frame_record(frame: int, pts_ns: int, sent_ns: int, mode: str = "NS", underrun: bool = False,
                 **extra) -> dict:
    """The log record of one output frame (pure)."""
    rec = {"frame": int(frame), "pts_ns": int(pts_ns), "sent_ns": int(sent_ns),
           "latency_ms": round((int(sent_ns) - int(pts_ns)) / 1e6, 3), "mode": str(mode),
           "underrun": bool(underrun)}
    rec.update(extra)
    return rec


class JsonlLog:
    def __init__(self, path):
        self.path = Path(path)
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        except OSError as exc:
            raise UserError(f"{self.path}: cannot write the log ({exc.strerror}); check the folder.") from None
        self.lines = 0

    def write(self, record: dict) -> None:
        line = json.dumps(record, separators=(",", ":"), default=_plain) + "\n"
        try:
            os.write(self._fd, line.encode("utf-8"))
        except OSError as exc:      # a full disk: the lines before are whole
            raise UserError(f"{self.path}: cannot write the log any more ({exc.strerror}); it keeps "
                            f"its first {self.lines} lines.") from None
        self.lines += 1

    def write_frame(self, frame: int, pts_ns: int, sent_ns: int, mode: str = "NS",
                    underrun: bool = False, **extra) -> None:
        self.write(frame_record(frame, pts_ns, sent_ns, mode, underrun, **extra))

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_jsonl(path) -> list[dict]:
    """Every record of a log (for bench and tests)."""
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
