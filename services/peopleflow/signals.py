"""SIGINT and SIGTERM handled by the running asyncio loop, and let go of before it closes.

`asyncio.run` closes the loop's self-pipe before it removes the loop's signal handlers: a
signal in between (the supervisor stopping a service that is just finishing) makes Python
print "Exception ignored when trying to write to the signal wakeup fd ... Bad file
descriptor" with a traceback. Removing the handlers ourselves, while the loop still runs,
closes that window.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from collections.abc import Callable, Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def stop_signals(handler: Callable[[], None], ignore_after: bool = False) -> Iterator[None]:
    """Call `handler` on SIGINT and SIGTERM inside the block.

    After it the default actions return, or with `ignore_after` the signals are ignored: a
    service that has finished has nothing left to stop, and exits by itself in a moment.
    """
    loop = asyncio.get_running_loop()
    added = []
    for sig in STOP_SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread
            loop.add_signal_handler(sig, handler)
            added.append(sig)
    try:
        yield
    finally:
        for sig in added:
            loop.remove_signal_handler(sig)
            if ignore_after:
                signal.signal(sig, signal.SIG_IGN)
