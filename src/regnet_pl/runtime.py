"""Where torch runs for a command: its ``--device`` and ``--threads``."""

from __future__ import annotations

import argparse

import torch

# torch 2.13 deprecates a pytree check that Lightning and torch's own exporters still make: the warning says
# nothing a regnet user can act on (filtered by training.quiet_lightning and export)
LEAFSPEC_WARNING = r"`isinstance\(treespec, LeafSpec\)` is deprecated"
# the same as a PYTHONWARNINGS entry, for processes started afresh: a literal start of the message, which may
# hold no comma (PYTHONWARNINGS separates its entries by commas)
LEAFSPEC_PYTHONWARNINGS = "ignore:`isinstance(treespec:FutureWarning"


_DEVICES = "cpu, cuda, cuda:N (a GPU's index) or auto"


def resolve_device(name: str) -> torch.device:
    """``auto`` → cuda if available else cpu; anything else must be a torch device this machine and this torch
    build have (torch's own errors for a missing mps or xpu come as tracebacks from deep inside a forward)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name}: not a torch device; expected {_DEVICES}") from None
    if device.type == "cpu":
        return device
    backend = getattr(torch, device.type, None)
    available = getattr(backend, "is_available", None)
    if device.type == "meta" or available is None:
        raise ValueError(f"--device {name}: regnet-pl cannot compute on {device.type!r}; expected {_DEVICES}")
    if not available():
        what = "CUDA" if device.type == "cuda" else device.type
        raise ValueError(f"--device {name}: {what} is not available on this machine (torch {torch.__version__}); "
                         "use cpu or auto")
    count = backend.device_count()
    if device.index is not None and device.index >= count:
        raise ValueError(f"--device {name}: this machine has {count} {device.type} device(s), "
                         f"indices 0..{count - 1}")
    return device


def add_threads_argument(p: argparse.ArgumentParser,
                         what: str = "(default: torch's, one per core; 1 on a machine busy with other work, "
                                     "where small ops stall on oversubscribed threads)") -> None:
    p.add_argument("--threads", type=int, help=f"torch intra-op threads {what}")


def set_threads(threads: int | None) -> None:
    """``--threads``: torch's intra-op thread count, unless None (torch's default)."""
    if threads is None:
        return
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
