"""Ctrl-C that CasADi cannot swallow.

CasADi checks for signals inside its solvers and turns a Ctrl-C into a failed solve
(IPOPT's ``NonIpopt_Exception_Thrown``, or a RuntimeError from sqpmethod), so the
KeyboardInterrupt never reaches Python and a half-solved result looks like a result.
``interruptible()`` records the signal itself: the solve still aborts at once, and the
interrupt is raised again when the solver returns (or at the next ``check()``).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


class InterruptFlag:
    """Whether Ctrl-C arrived inside the watched block; ``check()`` raises KeyboardInterrupt if so."""

    def __init__(self) -> None:
        self.hit = False

    def check(self) -> None:
        if self.hit:
            raise KeyboardInterrupt


@contextmanager
def interruptible() -> Iterator[InterruptFlag]:
    """Watch a block of solver calls; a Ctrl-C inside it always ends as KeyboardInterrupt."""
    flag = InterruptFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: object) -> None:
        flag.hit = True
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    except Exception:
        if flag.hit:
            raise KeyboardInterrupt from None
        raise
    finally:
        signal.signal(signal.SIGINT, previous)
    flag.check()
