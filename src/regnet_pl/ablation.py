"""Does a cascade use the camera? The protocol again with every frame's image swapped for another frame's.

A network that matches the LiDAR scan to the camera image gets worse when frame ``i``'s image is
replaced by the image of frame ``(i + n // 2) mod n`` of the same sequence (same size, same rig, a view
half a sequence away). One that regresses the decalibration from the depth image alone does not: on a
vehicle the ground plane alone fixes roll, pitch and height, and with one rig in every training drive the
LiDAR's scan pattern gives away where the rig's LiDAR sits. Such a network has learned the training
rig, not calibration, and errors that do not change under the swap are errors of that kind.

:class:`SwappedImages` wraps a :class:`~regnet_pl.data.frame.FrameSource`; :func:`camera_dependence`
compares the final-stage errors of the two runs per axis.

:func:`stream_liveness` is the cheaper and more direct check: while the protocol runs, the fraction of each
expert's RGB and depth stream channels that fire on some frame. A stream at 0 is dead (every ReLU of its
last block is zero on every input), and the expert's estimates cannot depend on that input at all.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import numpy as np

from regnet_pl.cascade import Cascade
from regnet_pl.data.frame import DataError, Frame, FrameSource, swap_partner
from regnet_pl.metrics import COMPONENTS, LiveChannels
from regnet_pl.models.nin import STREAMS, stream_channels

__all__ = ["SWAP", "SwappedImages", "camera_dependence", "dead_streams", "stream_liveness"]

SWAP = "frame i of a sequence of n frames is given the camera image of frame (i + n // 2) mod n"


class SwappedImages:
    """``source`` with frame ``i``'s image replaced by frame ``(i + len // 2) mod len``'s; LiDAR points,
    calibration and frame id unchanged. Needs at least 2 frames."""

    def __init__(self, source: FrameSource) -> None:
        if len(source) < 2:
            raise DataError(f"{source.name}: swapping camera images needs at least 2 frames, it has {len(source)}")
        self.source = source
        self.name = source.name
        self.K: np.ndarray = source.K
        self.T_cam_velo: np.ndarray = source.T_cam_velo
        self.image_size: tuple[int, int] = source.image_size
        self.camera_frame: str = source.camera_frame

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> Frame:
        n = len(self.source)
        if not -n <= index < n:
            raise IndexError(f"{self.name}: frame index {index} out of range for {n} frames")
        index %= n
        return replace(self.source[index], image=self.source[swap_partner(index, n)].image)


def camera_dependence(stages: Sequence[dict[str, Any]], swapped: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Final-stage mean errors per component (as in :func:`regnet_pl.protocol.summarize`) with each frame's
    own image (``own``) and with :class:`SwappedImages` (``swapped``), per mode (``single``, ``filtered``;
    None where the run has no filter), and ``ratio`` = swapped / own (1.0: the camera is not used)."""
    out: dict[str, Any] = {}
    for mode in ("single", "filtered"):
        own, other = stages[-1][mode], swapped[-1][mode]
        if own is None or other is None:
            out[mode] = None
            continue
        out[mode] = {c: {"own": own[f"{c}_mean"], "swapped": other[f"{c}_mean"],
                         "ratio": other[f"{c}_mean"] / own[f"{c}_mean"] if own[f"{c}_mean"] > 0 else None}
                     for c in COMPONENTS}
    return out


@contextmanager
def stream_liveness(cascade: Cascade) -> Iterator[list[dict[str, LiveChannels] | None]]:
    """While the block runs, every forward pass of each RegNet expert's RGB and depth streams updates one
    :class:`~regnet_pl.metrics.LiveChannels` per stream: a ``{"rgb": …, "depth": …}`` per stage, in stage
    order; None for an expert whose model has no such streams."""
    live: list[dict[str, LiveChannels] | None] = []
    hooks = []
    try:
        for expert in cascade.experts:
            network = getattr(expert.model, "network", None)
            if not all(hasattr(network, s) for s in STREAMS):
                live.append(None)
                continue
            live.append({name: LiveChannels(stream_channels(getattr(network, name))) for name in STREAMS})
            hooks += [metric.watch(getattr(network, name)) for name, metric in live[-1].items()]
        yield live
    finally:
        for hook in hooks:
            hook.remove()


def dead_streams(live: Sequence[dict[str, Any]]) -> dict[str, list[str]]:
    """Stream → ``"<stage> (<name>)"`` of every stage in ``live`` (the ``live_channels`` entries of
    :func:`regnet_pl.evaluation.evaluate`) where no channel of that stream fired; streams with none left out."""
    dead = {s: [f"{e['stage']} ({e['name']})" for e in live if e.get(s) == 0] for s in STREAMS}
    return {s: stages for s, stages in dead.items() if stages}
