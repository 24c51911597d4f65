"""How an evfleet process stops: on SIGINT, SIGTERM or SIGHUP alike, and never after its parent.

SIGTERM is what systemd, docker and a shell's `kill` send, SIGHUP what a closed terminal sends; both unwind
like Ctrl-C (a KeyboardInterrupt), so sessions close in `finally` and `up` stops its children. A child of
`up` is told its parent's pid (`PARENT_ENV`) and asks the kernel for a SIGTERM when that parent dies
(`PR_SET_PDEATHSIG`, Linux): a parent killed with SIGKILL, which runs no `finally`, leaves no child behind.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
from collections.abc import Iterator

# SIGINT too, though Python turns it into KeyboardInterrupt already: asyncio.run replaces Python's own handler
# (not ours) with one that only cancels the main task, which a coroutine blocked in zenoh.open never sees.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
PARENT_ENV = "EVFLEET_PARENT_PID"
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def stop_on_signals() -> None:
    """SIGINT, SIGTERM and SIGHUP raise KeyboardInterrupt in the main thread, as Ctrl-C does (main thread only)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _interrupt)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Ignore the stop signals for the block (a stop already under way, bounded by its own grace period): a
    second Ctrl-C or SIGTERM must not cut it short and leave children unwaited. Off the main thread: a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def child_env(env: dict[str, str]) -> dict[str, str]:
    """`env` for a child that must die with this process (see `die_with_parent`)."""
    return {**env, PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """A child started with `child_env`: SIGTERM when the parent dies; gone now if it already has.

    The variable is consumed, so that a grandchild does not take its grandparent for its parent."""
    parent = os.environ.pop(PARENT_ENV, None)
    if parent is None or not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        return  # not fatal: the parent still stops its children when it can run its `finally`
    if str(os.getppid()) != parent:  # it died before the prctl: no signal will come
        sys.exit(130)
