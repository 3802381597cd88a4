"""What this process uses and where it runs: resident memory, CPU time, its start on the monotonic
clock, and the machine (cores, CPU model, load, torch threads) that every bench JSON names."""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path


def rss_now_mb() -> float:
    """Current resident set size (not the peak) of this process."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:
        return rss_peak_mb()               # no /proc: the peak is the nearest number there is


def rss_peak_mb() -> float:
    """Peak resident set size of this process."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def cpu_time_s() -> float:
    t = os.times()
    return t.user + t.system


def process_start_monotonic_ns() -> int | None:
    """When this process started, on CLOCK_MONOTONIC (from /proc/self/stat, 10 ms resolution)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])          # field 22 of stat(5), counting after "(comm)"
        since_boot_s = time.clock_gettime(time.CLOCK_BOOTTIME)
        age_s = since_boot_s - start_ticks / os.sysconf("SC_CLK_TCK")
        return time.monotonic_ns() - int(age_s * 1e9)
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    import torch
    return {"nproc": usable, "cpu_count": os.cpu_count(), "cpu_model": cpu, "loadavg_at_start": load,
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads()}
