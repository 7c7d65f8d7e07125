"""Process settings for a real-time servo loop: CPU pinning, SCHED_FIFO, garbage collector, timer slack.

A closed loop paced by a wall clock misses its deadline whenever the process that must answer
is not running: another process holds its core, the garbage collector walks the heap, or a
sleep ends late. :func:`apply_realtime` takes the usual counter-measures, each optional, and
says what it could and could not do (nothing here raises: a bench without the privilege still
runs, only less punctually). Used by the host (``scripts/bench_bridge.py``) and by the emulated
bridge (``python -m firmware_sim serve --pin/--gc-off/--rt-priority``).

* ``cpu``: pin the process to one core (``os.sched_setaffinity``), so that the host and the
  device do not take turns on one core while the other is idle;
* ``fifo_priority``: SCHED_FIFO at that priority (1..99; needs root or CAP_SYS_NICE), so that
  ordinary processes cannot delay it;
* ``gc_off``: ``gc.freeze()`` everything allocated so far and ``gc.disable()`` the collector;
  the servo path allocates only short-lived tuples, which reference counting frees, so the
  heap does not grow (a long run that creates reference cycles would);
* ``timer_slack_ns``: the kernel may end a normal thread's sleep up to its timer slack late
  (50 µs by default); 1 ns makes ``select`` timeouts as punctual as the scheduler allows
  (SCHED_FIFO threads have no slack anyway).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass, field

__all__ = ["RealtimeSettings", "apply_realtime", "machine_cpu_jiffies", "set_timer_slack_ns"]

_PR_SET_TIMERSLACK = 29


@dataclass
class RealtimeSettings:
    """What :func:`apply_realtime` did: ``applied`` and ``failed`` are short human-readable notes."""

    applied: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)

    def describe(self) -> str:
        parts = []
        if self.applied:
            parts.append(", ".join(self.applied))
        if self.failed:
            parts.append("NOT applied: " + "; ".join(self.failed))
        return "; ".join(parts) if parts else "defaults (no real-time settings)"


def set_timer_slack_ns(ns: int) -> str | None:
    """``prctl(PR_SET_TIMERSLACK, ns)`` for this thread; None on success, else why not."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
            return os.strerror(ctypes.get_errno())
    except (OSError, AttributeError) as exc:
        return str(exc)
    return None


def apply_realtime(*, cpu: int | None = None, fifo_priority: int | None = None, gc_off: bool = False,
                   timer_slack_ns: int | None = None) -> RealtimeSettings:
    """Apply the requested settings to this process (see module docstring)."""
    out = RealtimeSettings()
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            out.applied.append(f"pinned to CPU {cpu}")
        except (AttributeError, OSError, ValueError) as exc:
            out.failed.append(f"pin to CPU {cpu}: {exc}")
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            out.applied.append(f"SCHED_FIFO {fifo_priority}")
        except (AttributeError, OSError) as exc:
            out.failed.append(f"SCHED_FIFO {fifo_priority}: {exc} (needs root or CAP_SYS_NICE)")
    if timer_slack_ns is not None:
        why = set_timer_slack_ns(timer_slack_ns)
        if why is None:
            out.applied.append(f"timer slack {timer_slack_ns} ns")
        else:
            out.failed.append(f"timer slack {timer_slack_ns} ns: {why}")
    if gc_off:
        gc.collect()
        gc.freeze()
        gc.disable()
        out.applied.append("gc frozen and off")
    return out


def machine_cpu_jiffies() -> list[int]:
    """The machine's CPU time counters from /proc/stat (user nice system idle iowait irq softirq
    steal, in jiffies); zeros where there is no /proc. Two readings bracket a run: the share of
    "steal" between them is the time the hypervisor took from this guest."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return [0] * 8
