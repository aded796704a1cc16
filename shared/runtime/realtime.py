"""Real-time scheduling of the control path (Linux ``SCHED_FIFO``), opt-in.

A control loop's deadline is a period; on a busy computer the kernel's fair scheduler can keep a
woken thread waiting for tens of milliseconds behind CPU-bound work (measured here: a 1 ms sleeper
waited up to 47 ms beside eight MuJoCo simulations on two cores). A thread at a ``SCHED_FIFO``
priority runs as soon as it is woken, ahead of every normal thread. The processes on the control
path are light - hand-IO, the optimizer (~0.2 ms a hand a step), the router - so they can take it;
heavy work (simulators, training) must not run at it: real-time threads that fill a core are
throttled by the kernel for 50 ms of every second (``kernel.sched_rt_runtime_us``), and CPU-bound
threads at it delay the light ones (measured with eight simulated hands on two cores: the control
path alone at it, 0-2 deadline misses a minute; the simulators at it too, 1 to 50).

Threads inherit the policy of the thread that starts them, so a service asks at the very start of
its process, before its bus (zenoh's runtime threads) exists. Needs ``CAP_SYS_NICE`` or an ``rtprio`` limit
(``ulimit -r``; Docker: ``cap_add: [SYS_NICE]``); refused, the service says so once and runs with
normal scheduling - never a service that will not start because of it.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from typing import Callable

log = logging.getLogger("grasp.realtime")

#: Highest priority we hand out: 99 is left to the kernel's own watchdogs and migration threads.
MAX_PRIORITY = 98

HOW_TO_ALLOW = "needs CAP_SYS_NICE or an rtprio limit (`ulimit -r 98`; Docker: cap_add: [SYS_NICE] with ulimits: rtprio: 98)"


def supported() -> bool:
    """Whether this platform has ``SCHED_FIFO`` (Linux and most Unixes; not Windows or macOS)."""
    return hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")


def current_priority() -> int:
    """The calling thread's ``SCHED_FIFO`` priority; 0 when it is not real-time."""
    if not supported() or os.sched_getscheduler(0) != os.SCHED_FIFO:
        return 0
    return int(os.sched_getparam(0).sched_priority)


def enter_realtime(priority: int, who: str, warn: Callable[[str], None] | None = None, whole_process: bool = True) -> bool:
    """Put the calling thread (and every thread it starts from now on) at ``SCHED_FIFO``
    ``priority``; 0 asks for nothing. ``whole_process``: the process's other threads too (those a
    library started at import, e.g. BLAS's pool), where ``/proc`` lists them. True when it took;
    refused (no privilege, no such policy), ``warn`` - a logger's warning by default - is told why
    and how to allow it, and False returned."""
    if priority <= 0:
        return False
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"a real-time priority is 1..{MAX_PRIORITY}, got {priority}")
    say = warn or log.warning
    if not supported():
        say(f"{who}: real-time priority {priority} asked, but this platform has no SCHED_FIFO; normal scheduling")
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        say(f"{who}: real-time priority {priority} refused: {HOW_TO_ALLOW}; running with normal scheduling")
        return False
    except OSError as err:
        say(f"{who}: real-time priority {priority} refused ({err}); running with normal scheduling")
        return False
    if whole_process:
        for tid in _other_threads():
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            except OSError:  # it ended meanwhile
                pass
    return True


def _other_threads() -> list[int]:
    """The ids of this process's threads but the calling one (Linux; empty elsewhere)."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []
    me = threading.get_native_id()
    return [t for t in tids if t != me]


def enter_realtime_and_say(priority: int, who: str) -> bool:
    """A process's start: :func:`enter_realtime` (its whole process), the outcome told - one line
    on stdout when it took, the reason as a warning on stderr when refused."""
    took = enter_realtime(priority, who, warn=lambda m: print(f"warning: {m}", file=sys.stderr, flush=True))
    if took:
        print(f"{who}: real-time priority {priority} (SCHED_FIFO)", flush=True)
    return took
