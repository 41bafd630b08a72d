"""Whether a Ctrl-C arrived during a command, also after Lightning has turned it into ``SystemExit(1)``."""

from __future__ import annotations

import signal
import threading


class Interrupts:
    """Notes a Ctrl-C before Python turns it into KeyboardInterrupt: Lightning ends a fit it interrupts with
    SystemExit(1), which would otherwise exit 1 (not 130) from every command that trains."""

    seen = False

    @classmethod
    def handler(cls, signum: int, frame: object) -> None:
        cls.seen = True
        signal.default_int_handler(signum, frame)

    @classmethod
    def install(cls) -> object | None:
        """Put the handler in place of Python's default one (never in place of a program's own); → what it replaced,
        to put back, or None."""
        cls.seen = False
        if threading.current_thread() is not threading.main_thread():
            return None
        current = signal.getsignal(signal.SIGINT)
        if current is not signal.default_int_handler:
            return None
        signal.signal(signal.SIGINT, cls.handler)
        return current


def interrupted(exit_: SystemExit) -> bool:
    """Is this ``SystemExit`` Lightning's answer to a Ctrl-C during a fit (not a bad setting, code 2)?"""
    return Interrupts.seen and exit_.code == 1
