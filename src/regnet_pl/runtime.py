"""Where torch runs for a command: its ``--device`` and ``--threads``."""

from __future__ import annotations

import argparse

import torch

# torch 2.13 deprecates a pytree check that Lightning and torch's own exporters still make: the warning says
# nothing a regnet user can act on (filtered by training.quiet_lightning and export)
LEAFSPEC_WARNING = r"`isinstance\(treespec, LeafSpec\)` is deprecated"


def resolve_device(name: str) -> torch.device:
    """``auto`` → cuda if available else cpu; anything else must be a torch device that exists."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"--device: {err}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine")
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
