"""Signals during pycolmap's C++ calls made in this process (:func:`signals_kept`); the long
ones run in a child process instead (:mod:`.child`).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["signals_kept"]


@contextlib.contextmanager
def signals_kept() -> Iterator[None]:
    """Deliver a Ctrl-C or SIGTERM that arrives during the block once it ends, even if a
    pycolmap call in it swallowed the exception.

    A signal that arrives while pycolmap's bundle adjustment runs is handled when the solve
    returns (measured on dino: a 46 s round ran to its end), and the exception raised then did
    not always come out of the call: the caller went on to the next round, Ctrl-C was lost. Here
    the signal is recorded, and the handler installed before is called with it as the block
    ends (a ``KeyboardInterrupt``, the CLI's SIGTERM exception). Outside the main thread
    signals cannot be handled and the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    # An ignored signal stays ignored (SIGINT in a background job of a script).
    previous = {s: h for s in (signal.SIGINT, signal.SIGTERM)
                if (h := signal.getsignal(s)) != signal.SIG_IGN}

    def record(signum: int, frame: object) -> None:
        received.append(signum)
        raise KeyboardInterrupt  # what stops pycolmap's solver at its next check

    for signum in previous:
        signal.signal(signum, record)
    try:
        yield
    except KeyboardInterrupt:
        if not received:
            raise
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if received:
        _deliver(received[0], previous[received[0]])


def _deliver(signum: int, handler: Any) -> None:
    """Act on ``signum`` as ``handler`` (what ``signal.getsignal`` returned) would have."""
    if callable(handler):
        handler(signum, None)
    elif handler == signal.SIG_DFL:
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
