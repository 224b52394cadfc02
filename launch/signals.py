"""Process signal policy, owned by the launch layer.

What SIGINT and SIGTERM do to a process is a decision for whoever started the process, not for a
library it runs: world/ and agent/ only make sure their ``finally`` blocks leave things in order
(a recording part closed, a session left), and the commands here decide which signals end the
process through those blocks. Python can only install handlers in the main thread; elsewhere these
helpers leave the handlers as they are.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

Handler = Any  # what signal.getsignal returns: a callable, SIG_DFL, SIG_IGN or None


def interrupt(signum: int) -> BaseException:
    """The exception for a signal that takes Ctrl-C's path (cleanup, then "interrupted", exit 130)."""
    return KeyboardInterrupt()


def exit_status(signum: int) -> BaseException:
    """The exception for a signal that ends the process with the shell's status for it (128 + signal)."""
    return SystemExit(128 + signum)


def raise_on(exc: Callable[[int], BaseException], *signals: int) -> dict[int, Handler]:
    """From now on each of ``signals`` raises ``exc(signum)`` in the main thread; returns the
    handlers it replaced, for :func:`restore` (empty outside the main thread: nothing installed)."""
    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum, frame):
        raise exc(signum)

    return {s: signal.signal(s, handler) for s in signals}


def restore(old: dict[int, Handler]) -> None:
    """Put back the handlers :func:`raise_on` replaced."""
    for s, h in old.items():
        signal.signal(s, h if h is not None else signal.SIG_DFL)


@contextlib.contextmanager
def raising_on(exc: Callable[[int], BaseException],
               *signals: int) -> Iterator[None]:
    """Within the block, each of ``signals`` (default SIGINT and SIGTERM) raises ``exc(signum)``;
    the old handlers come back after it, however it ends."""
    old = raise_on(exc, *(signals or (signal.SIGINT, signal.SIGTERM)))
    try:
        yield
    finally:
        restore(old)


def closing_on_signals(recording: bool) -> contextlib.AbstractContextManager:
    """Around a world or robot process's main: when it records, SIGINT and SIGTERM end it with
    exit status 128 + signal through its ``finally`` blocks, which close its recording part (the
    launcher merges only the parts that verify); without a recording, the signals keep their
    default actions."""
    return raising_on(exit_status, signal.SIGINT, signal.SIGTERM) if recording else contextlib.nullcontext()
