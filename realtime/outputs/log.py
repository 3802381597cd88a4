"""`--log OUT.jsonl`: one JSON object per output frame, every line complete.

Each record is written as a whole line, straight to a file opened for appending (``os.write``,
repeated until every byte is written, since a full disk or a file-size limit can write a part), so
the file is flushed line by line. A write that fails part way cuts the file back to its last whole
line, and the error says how many lines it keeps. Fields (the contract, shared with ``bench``):

    {"frame": k, "pts_ns": ..., "sent_ns": ..., "latency_ms": (sent_ns - pts_ns) / 1e6,
     "mode": "NS|SS|LS", "underrun": false, ...extra fields given by the caller}

Times are CLOCK_MONOTONIC nanoseconds (integers); ``latency_ms`` is rounded to microseconds.
"""
from __future__ import annotations

import errno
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
        self._size = 0          # bytes of the whole lines written: the file's length

    def write(self, record: dict) -> None:
        data = (json.dumps(record, separators=(",", ":"), default=_plain) + "\n").encode("utf-8")
        view, done = memoryview(data), 0
        try:
            while done < len(data):     # a full disk or a file-size limit writes only a part
                n = os.write(self._fd, view[done:])
                if n <= 0:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                done += n
        except OSError as exc:
            whole = self._cut_back(done)
            if whole:
                raise UserError(f"{self.path}: cannot write the log any more ({exc.strerror}); it keeps "
                                f"its first {self.lines} lines.") from None
            raise UserError(f"{self.path}: cannot write the log any more ({exc.strerror}); it keeps its "
                            f"first {self.lines} lines and a part of the next one, which a reader must "
                            f"skip.") from None
        except BaseException:           # a second Ctrl-C mid-write: no half line either
            self._cut_back(done)
            raise
        self.lines += 1
        self._size += len(data)

    def _cut_back(self, written: int) -> bool:
        """Remove the part of a line a failed write left; True when the file holds whole lines only."""
        if not written:
            return True
        try:
            os.ftruncate(self._fd, self._size)
        except OSError:
            return False
        return True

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
