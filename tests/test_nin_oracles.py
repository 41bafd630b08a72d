"""RegNet's network: argument checks and the layer widths the module docstring fixes, counted by hand."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from regnet_pl.models.nin import NiNBlock, RegNetNetwork, rgb_convs

SMALL = (64, 192)


def test_a_negative_number_of_1x1_convolutions_is_refused():
    with pytest.raises(ValueError, match="n_1x1 must be >= 0, got -1"):
        NiNBlock(3, 8, 3, n_1x1=-1)


@pytest.mark.parametrize("kwargs, error", [({"representation_dim": 0}, "representation_dim must be >= 1"),
                                           ({"depth_width": 0.0}, "depth_width must be > 0"),
                                           ({"width": 0.0}, "width must be > 0")])
def test_network_refuses_a_zero_size(kwargs, error):
    with pytest.raises(ValueError, match=error):
        RegNetNetwork(**{"representation_dim": 8, "input_size": SMALL, **kwargs})


def test_matching_and_fc_widths_scale_with_width():
    """At width 0.25: matching 512·0.25 = 128 channels, FC 512·0.25 = 128 hidden (module docstring's layout)."""
    net = RegNetNetwork(8, input_size=SMALL, width=0.25)
    matching = [m for m in net.matching.modules() if isinstance(m, nn.Conv2d)]
    assert [m.in_channels for m in matching][0] == 96 + 48  # the two streams' 384·0.25 + 384·0.25·0.5
    assert all(m.out_channels == 128 for m in matching) and len(matching) == 9
    assert net.fc1.out_features == 128 and net.fc2.in_features == 128 and net.fc2.out_features == 8


def test_the_output_is_unbounded_below():
    """No ReLU after fc2: a network whose fc2 bias is negative outputs negative numbers (targets lie in ±f)."""
    net = RegNetNetwork(6, input_size=SMALL, width=0.1)
    with torch.no_grad():
        net.fc2.bias.fill_(-5.0)
        out = net(torch.zeros(1, 3, *SMALL), torch.zeros(1, 1, *SMALL))
    assert (out < 0).all()


def test_channel_counts_round_to_the_nearest_integer():
    """width 0.1: conv1 96·0.1 = 9.6 → 10 channels, the depth stream's 96·0.05 = 4.8 → 5 (not truncated to 9, 4)."""
    net = RegNetNetwork(6, input_size=SMALL, width=0.1)
    first = [next(m for m in s.modules() if isinstance(m, nn.Conv2d)).out_channels for s in (net.rgb, net.depth)]
    assert first == [10, 5]


def test_stream_layers_are_caffe_nin_imagenets():
    """conv1 11×11 stride 4 pad 0, conv2 5×5 pad 2, conv3 3×3 pad 1 (nin_imagenet's prototxt), both streams."""
    net = RegNetNetwork(8, input_size=SMALL, width=0.25)
    for stream in (net.rgb, net.depth):
        kxk = [(m.kernel_size, m.stride, m.padding) for m in stream.modules()
               if isinstance(m, nn.Conv2d) and m.kernel_size != (1, 1)]
        assert kxk == [((11, 11), (4, 4), (0, 0)), ((5, 5), (1, 1), (2, 2)), ((3, 3), (1, 1), (1, 1))]
        pools = [(m.kernel_size, m.stride, m.ceil_mode) for m in stream.modules() if isinstance(m, nn.MaxPool2d)]
        assert pools == [(3, 2, True)] * 2


def test_an_input_of_another_height_is_refused_even_when_its_features_would_fit():
    """65 rows give the same feature grid as 64: without the height check the network ran on the wrong size."""
    net = RegNetNetwork(6, input_size=SMALL, width=0.1)
    message = r"image must be B×3×64×192 \(the network's input_size\), got \(1, 3, 65, 192\)"
    with pytest.raises(ValueError, match=message):
        net(torch.zeros(1, 3, 65, 192), torch.zeros(1, 1, 65, 192))
    with pytest.raises(ValueError, match=r"depth must be B×1×64×192"):
        net(torch.zeros(1, 3, *SMALL), torch.zeros(1, 1, 65, 192))


def test_rgb_weights_pretrained_at_another_input_size_warn(tmp_path):
    net = RegNetNetwork(8, input_size=SMALL)  # width 1: the RGB stream a weights file fits
    state = {f"{name}.{p}": getattr(conv, p).detach().clone()
             for name, conv in rgb_convs(net.rgb).items() for p in ("weight", "bias")}
    path = tmp_path / "rgb.pth"
    torch.save({"state_dict": state, "input_convention": "rgb_01", "input_size": [32, 96]}, path)
    with pytest.warns(UserWarning, match=r"pretrained on a 32×96 input \(height×width\), this network takes 64×192"):
        net.load_rgb_weights(path)
