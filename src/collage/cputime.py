"""CPU time of this process and of the helper processes it used.

`getrusage` counts this process's threads and the children it has reaped, but not
simulator workers started through a fork server (they are the server's children), so
pools that run work elsewhere report their workers' CPU seconds here with
`add_helper_cpu`. A stage's CPU time is the difference of `cpu_seconds()` around it.
"""

from __future__ import annotations

import resource
import threading

_lock = threading.Lock()
_helper_seconds = 0.0  # process-wide, like the rusage counters it complements


def add_helper_cpu(seconds: float) -> None:
    """Count CPU seconds that a helper process spent on this process's behalf."""
    global _helper_seconds
    with _lock:
        _helper_seconds += float(seconds)


def cpu_seconds() -> float:
    """User + system CPU of this process, its reaped children and reported helpers."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    with _lock:
        helpers = _helper_seconds
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime + helpers
