"""How a command ends: whether a Ctrl-C arrived (also after Lightning turned it into ``SystemExit(1)``), and
whether ``REGNET_DEBUG`` asks for tracebacks instead of one-line errors."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator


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


def debugging() -> bool:
    """``REGNET_DEBUG`` is set: errors a command would say in one line are raised with their traceback."""
    return bool(os.environ.get("REGNET_DEBUG"))


def program() -> str:
    """``lightning`` when run as ``lightning fit --config …`` (the design card's spelling), else ``regnet``: the name
    a command's messages start with."""
    return "lightning" if os.path.basename(sys.argv[0]) == "lightning" else "regnet"


def say_error(command: str, err: BaseException, label: str = "error: ") -> None:
    """``<program> <command>: error: <err>`` on stderr (``regnet``, or ``lightning`` as :func:`program` says, like
    every other line of the command's), the one line a bad input ends with; under ``REGNET_DEBUG`` the error is
    raised again instead, with its traceback. Call it from an ``except`` clause."""
    if debugging():
        raise err
    print(f"{program()} {command}: {label}{err}", file=sys.stderr)


@contextlib.contextmanager
def terminated_as_exit() -> Iterator[None]:
    """A SIGTERM (systemctl stop, docker stop, timeout) raises ``SystemExit(143)`` in the main thread, so that
    ``except BaseException`` / ``finally`` clauses keep what was done; Python's default would end the process at
    once, without them. Outside the main thread, or where a program has its own handler, nothing changes."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) not in (
            signal.SIG_DFL, None):
        yield
        return

    def handler(signum: int, frame: object) -> None:
        print("terminated (SIGTERM)", file=sys.stderr, flush=True)
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
