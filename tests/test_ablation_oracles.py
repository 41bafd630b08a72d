"""Oracles for regnet_pl.ablation that mutation testing showed missing: the swapped source as its wrapped source
(calibration, camera frame, the whole negative index range, only indices 0..n-1 asked of the source), the final
stage compared in both modes, the liveness hooks of each stream (and their removal), and dead_streams' table."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from regnet_pl.ablation import SwappedImages, camera_dependence, dead_streams, stream_liveness
from regnet_pl.data.rig import open_source
from regnet_pl.metrics import COMPONENTS

DRIVE = "2011_09_26/2011_09_26_drive_{:04d}_sync"


class _NonNegativeOnly:
    """A frame source that takes only indices 0..n-1, as a source indexing a file list by position may."""

    def __init__(self, source) -> None:
        self.source, self.name, self.K, self.T_cam_velo = source, source.name, source.K, source.T_cam_velo
        self.image_size, self.camera_frame = source.image_size, source.camera_frame
        self.asked: list[int] = []

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int):
        if not 0 <= index < len(self):
            raise IndexError(index)
        self.asked.append(index)
        return self.source[index]


def test_the_swapped_source_keeps_the_calibration_and_camera_frame_of_its_source(tiny_synthetic_root):
    source = open_source(tiny_synthetic_root / DRIVE.format(1))
    swapped = SwappedImages(source)
    assert np.array_equal(swapped.K, source.K) and np.array_equal(swapped.T_cam_velo, source.T_cam_velo)
    assert swapped.camera_frame == source.camera_frame and swapped.image_size == source.image_size


def test_every_negative_index_is_a_frame_and_the_source_sees_only_0_to_n_minus_1(tiny_synthetic_root):
    strict = _NonNegativeOnly(open_source(tiny_synthetic_root / DRIVE.format(1)))
    swapped = SwappedImages(strict)
    # n = 3: frame i gets the image of (i + 1) mod 3
    for index, own, partner in ((-3, 0, 1), (-2, 1, 2), (-1, 2, 0)):
        strict.asked.clear()
        got = swapped[index]
        assert sorted(strict.asked) == sorted([own, partner])
        assert got.frame_id == strict.source[own].frame_id
        assert np.array_equal(got.image, strict.source[partner].image)
    with pytest.raises(IndexError, match="frame index -4 out of range for 3 frames"):
        swapped[-4]


def _stage(value: float, filtered: float | None) -> dict:
    return {"single": {f"{c}_mean": value for c in COMPONENTS},
            "filtered": None if filtered is None else {f"{c}_mean": filtered for c in COMPONENTS}}


def test_camera_dependence_compares_the_final_stages_in_both_modes():
    own = [_stage(9.0, 9.0), _stage(2.0, 4.0)]
    swapped = [_stage(9.0, 9.0), _stage(3.0, 2.0)]  # stage 0 (H_init) is the same in both runs
    dep = camera_dependence(own, swapped)
    for c in COMPONENTS:
        assert dep["single"][c] == {"own": 2.0, "swapped": 3.0, "ratio": 1.5}
        assert dep["filtered"][c] == {"own": 4.0, "swapped": 2.0, "ratio": 0.5}
    # a filtered row needs both runs' filtered errors
    assert camera_dependence([_stage(2.0, 4.0)], [_stage(3.0, None)])["filtered"] is None
    assert camera_dependence([_stage(2.0, None)], [_stage(3.0, 2.0)])["filtered"] is None


def _stream(in_channels: int, bias: list[float]) -> nn.Sequential:
    conv = nn.Conv2d(in_channels, len(bias), 1)
    with torch.no_grad():
        conv.weight.zero_()
        conv.bias.copy_(torch.tensor(bias))
    return nn.Sequential(conv, nn.ReLU())


def test_stream_liveness_watches_each_stream_in_stage_order_until_the_block_ends():
    network = SimpleNamespace(rgb=_stream(3, [1.0, -1.0, -1.0, -1.0]), depth=_stream(1, [1.0, 1.0]))
    rgb_only = SimpleNamespace(rgb=_stream(3, [1.0]))
    cascade = SimpleNamespace(experts=[SimpleNamespace(model=SimpleNamespace()),  # a model without streams
                                       SimpleNamespace(model=SimpleNamespace(network=network)),
                                       SimpleNamespace(model=SimpleNamespace(network=rgb_only))])
    with stream_liveness(cascade) as live:
        network.rgb(torch.ones(1, 3, 2, 2))
        network.depth(torch.ones(1, 1, 2, 2))
    assert live[0] is None and live[2] is None and set(live[1]) == {"rgb", "depth"}
    # the convolutions' outputs are their biases: one of four RGB channels fires, both depth channels do
    assert live[1]["rgb"].compute().item() == 0.25 and live[1]["depth"].compute().item() == 1.0
    with torch.no_grad():
        network.rgb[0].bias.fill_(1.0)
    network.rgb(torch.ones(1, 3, 2, 2))  # after the block: no longer counted
    assert live[1]["rgb"].compute().item() == 0.25


def test_dead_streams_names_each_stage_where_a_stream_never_fired():
    live = [{"stage": 1, "name": "e1", "rgb": 0.5, "depth": 0.0},
            {"stage": 2, "name": "edge"},  # a stage without streams: not dead, absent
            {"stage": 3, "name": "e3", "rgb": None, "depth": None},
            {"stage": 4, "name": "e4", "rgb": 0.0, "depth": 0.0}]
    assert dead_streams(live) == {"rgb": ["4 (e4)"], "depth": ["1 (e1)", "4 (e4)"]}
    assert dead_streams(live[1:3]) == {}
