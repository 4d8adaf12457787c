"""Stop signals are let go of while the loop still runs, so a late SIGTERM never hits its closed self-pipe."""

import asyncio
import os
import signal

from peopleflow.signals import stop_signals


def wakeup_fd() -> int:
    fd = signal.set_wakeup_fd(-1)
    signal.set_wakeup_fd(fd)
    return fd


def test_a_signal_inside_the_block_calls_the_handler_and_none_is_wired_to_the_loop_after_it():
    seen = []

    async def main() -> tuple[int, int]:
        got = asyncio.Event()
        with stop_signals(lambda: (seen.append("stop"), got.set())):
            inside = wakeup_fd()
            os.kill(os.getpid(), signal.SIGTERM)
            await asyncio.wait_for(got.wait(), 5)
        return inside, wakeup_fd()

    before = signal.getsignal(signal.SIGTERM)
    try:
        inside, after = asyncio.run(main())
        assert seen == ["stop"]
        assert inside != -1, "the loop did not take SIGTERM"
        # The loop's self-pipe is closed before the loop forgets its handlers: none may be left by then.
        assert after == -1
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, before)


def test_a_finished_service_ignores_a_late_stop_signal():
    async def main() -> None:
        with stop_signals(lambda: None, ignore_after=True):
            await asyncio.sleep(0)

    before = (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT))
    try:
        asyncio.run(main())
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
        os.kill(os.getpid(), signal.SIGTERM)  # would end this test process if not ignored
    finally:
        signal.signal(signal.SIGTERM, before[0])
        signal.signal(signal.SIGINT, before[1])
