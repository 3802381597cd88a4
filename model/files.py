"""Writing an output file whole, with the permissions a plain `open()` would give it.

Every file the project makes (BVH, WAV, TSV, JSONL, checkpoints, caches, FGD extractors) is written
to a temporary file beside its target and renamed over it, so that a reader, or a run stopped half
way, never finds half a file (`os.replace` is atomic within one filesystem). `tempfile.mkstemp`
creates its file with mode 0600 whatever the umask; the finished file gets 0666 minus the umask, as
`open()` would create it (a file written over keeps its mode, as with `open()`), so a corpus or a
checkpoint made here is readable by whoever may read its folder. Where the filesystem refuses modes
(vfat/exFAT USB drives say EPERM), the file is written all the same with the mode it has there.
"""
from __future__ import annotations

import os
import stat
import tempfile
from contextlib import contextmanager
from pathlib import Path


def _umask() -> int:
    """The process umask, read without changing it where the system says it (Linux /proc)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)      # elsewhere: the only portable way to read it is to set it
    os.umask(mask)
    return mask


def new_file_mode() -> int:
    """The mode `open()` gives a new file: 0666 minus the umask."""
    return 0o666 & ~_umask()


def _mode_for(path: Path) -> int:
    """The mode `open(path, "w")` would leave: the existing file's own, else a new file's."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        return new_file_mode()


@contextmanager
def atomic_output(path, mode: str = "w", *, fsync: bool = False, suffix: str = ".tmp", **open_kwargs):
    """Open a temporary file beside `path` for writing; on a clean exit it gets the umask's mode and
    replaces `path`; on an error it is removed and `path` is untouched. `fsync`: flush it to disk
    before the rename (checkpoints, BVH recordings)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=folder)
    try:
        try:
            os.fchmod(fd, _mode_for(path))
        except OSError:                 # a filesystem without modes: keep the one it gives
            pass
        with os.fdopen(fd, mode, **open_kwargs) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
