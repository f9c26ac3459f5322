"""CPU time and resident memory of child processes, read from /proc (Linux).

The launcher samples these to report CPU seconds per simulated second and peak RSS per process;
where /proc is absent the figures are simply missing (None).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


@dataclass
class ProcSample:
    cpu_s: float
    rss_mb: float


def sample(pid: int) -> ProcSample | None:
    """User+system CPU seconds and resident set size (MB) of ``pid``, or None if unreadable."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode(errors="replace")
        with open(f"/proc/{pid}/statm", "rb") as f:
            statm = f.read().split()
    except OSError:
        return None
    # The command name may contain spaces; fields after the closing ')' are fixed.
    fields = stat.rsplit(")", 1)[-1].split()
    try:
        utime, stime = int(fields[11]), int(fields[12])
        rss_pages = int(statm[1])
    except (IndexError, ValueError):
        return None
    return ProcSample(cpu_s=(utime + stime) / _CLK_TCK, rss_mb=rss_pages * _PAGE / 1e6)


@dataclass
class ProcTrack:
    """Running peak RSS and last CPU time of one process."""

    cpu_s: float = 0.0
    peak_rss_mb: float = 0.0
    first_rss_mb: float | None = None
    last_rss_mb: float = 0.0

    def update(self, pid: int) -> None:
        s = sample(pid)
        if s is None:
            return
        self.cpu_s = s.cpu_s
        self.last_rss_mb = s.rss_mb
        self.peak_rss_mb = max(self.peak_rss_mb, s.rss_mb)
        if self.first_rss_mb is None:
            self.first_rss_mb = s.rss_mb
