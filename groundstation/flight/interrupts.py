"""Ctrl-C and SIGTERM once the flight is over: the logs are closed, and the vehicle's files kept,
before anything else.

In flight the event loop owns both signals (``MissionRunner.on_sigint``: hold, then land). Once the
flight has ended, the operator may still be pressing Ctrl-C; Python's default handler would then
raise KeyboardInterrupt inside the recorder's close or the rehearsal's tear-down, and the flight
would lose its summary, the vehicle's counters or the exit code it ended with (measured: ten
Ctrl-Cs in a row ended a rehearsal with exit -2 and no ``vehicle_stats.json``). ``deferred``
holds them off for the few seconds that takes: the first is said, none is acted on.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def line(what: str, signum: int = signal.SIGINT) -> str:
    """What the operator is told of a signal once the flight is over: ``Ctrl-C: WHAT first (the
    flight is over)``."""
    name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
    return f"{name}: {what} first (the flight is over)"


@contextlib.contextmanager
def deferred(what: str) -> Iterator[list[int]]:
    """Within the block, SIGINT and SIGTERM are noted, not acted on; the first one prints
    ``line(what)`` on stderr. Yields the list of signals noted. The
    previous handlers come back at the end. Nests; outside the main thread (where Python cannot
    set handlers) it does nothing."""
    noted: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield noted
        return

    def note(signum, _frame) -> None:
        noted.append(signum)
        if len(noted) == 1:
            print(line(what, signum), file=sys.stderr, flush=True)

    old = {s: signal.signal(s, note) for s in SIGNALS}
    try:
        yield noted
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
