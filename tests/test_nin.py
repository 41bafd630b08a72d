"""RegNet's network: shapes, minimum input size, ReLU placement, Kaiming/Xavier init, BatchNorm, NiN ImageNet weight
loading."""

from __future__ import annotations

import inspect
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from regnet_pl.models.nin import (
    CAFFE_RGB_LAYERS,
    NiNBlock,
    RegNetNetwork,
    check_input_size,
    feature_size,
    min_input_size,
)

SMALL = (64, 192)


def _inputs(batch: int, size: tuple[int, int], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, *size, generator=g) - 0.5, torch.rand(batch, 1, *size, generator=g) - 0.5


def _caffe_state(net: RegNetNetwork) -> dict[str, torch.Tensor]:
    """The network's RGB stream as a NiN ImageNet file with Caffe layer names (the documented format)."""
    blocks = [m for m in net.rgb if isinstance(m, NiNBlock)]
    state = {}
    for names, block in zip(CAFFE_RGB_LAYERS, blocks, strict=True):
        for name, conv in zip(names, block.convs, strict=True):
            state[f"{name}.weight"] = conv.weight.detach().clone()
            state[f"{name}.bias"] = conv.bias.detach().clone()
    return state


@pytest.mark.parametrize("dim", [6, 7, 8])
def test_output_shape_per_representation(dim):
    net = RegNetNetwork(dim, input_size=SMALL, width=0.25)
    out = net(*_inputs(2, SMALL))
    assert out.shape == (2, dim) and out.dtype == torch.float32


@pytest.mark.parametrize(
    "width, depth_width, size",
    [(0.25, 0.5, (64, 192)), (0.5, 0.25, (96, 320)), (0.125, 1.0, (188, 621)), (0.1, 0.5, (23, 23))],
)
def test_width_and_input_size_variants(width, depth_width, size):
    net = RegNetNetwork(8, input_size=size, width=width, depth_width=depth_width)
    image, depth = _inputs(1, size)
    rgb, dep = net.rgb(image), net.depth(depth)
    assert rgb.shape[1] == round(384 * width) and dep.shape[1] == round(384 * width * depth_width)
    feats = net.matching(torch.cat([rgb, dep], dim=1))
    assert tuple(feats.shape[-2:]) == feature_size(*size)
    assert net.fc1.in_features == feats[0].numel()
    assert net(image, depth).shape == (1, 8)


def test_full_kitti_size():
    net = RegNetNetwork(8)  # paper network at KITTI raw 375×1242
    assert feature_size(375, 1242) == (3, 10)
    assert net.fc1.in_features == 512 * 3 * 10
    with torch.no_grad():
        out = net(*_inputs(1, (375, 1242)))
    assert out.shape == (1, 8) and torch.isfinite(out).all()


@settings(max_examples=20, deadline=None)
@given(h=st.integers(23, 160), w=st.integers(23, 160))
def test_feature_size_matches_torch(h, w):
    """The analytic size plan (used for the FC and the config check) agrees with torch's layers."""
    net = RegNetNetwork(6, input_size=(h, w), width=0.05)
    with torch.no_grad():
        image, depth = _inputs(1, (h, w))
        feats = net.matching(torch.cat([net.rgb(image), net.depth(depth)], dim=1))
    assert tuple(feats.shape[-2:]) == feature_size(h, w)


def test_min_input_size_is_tight():
    n = min_input_size()
    RegNetNetwork(6, input_size=(n, n), width=0.1)(*_inputs(1, (n, n)))
    with pytest.raises(ValueError, match=rf"input_size .*\({n - 1}, {n}\).*minimum of {n}×{n}"):
        check_input_size(n - 1, n)
    with pytest.raises(ValueError, match="input_size"):
        RegNetNetwork(6, input_size=(n, n - 1), width=0.1)
    # torch itself rejects the smaller input, so the minimum is not conservative
    stream = RegNetNetwork(6, input_size=(n, n), width=0.1).rgb
    with pytest.raises(RuntimeError):
        stream(torch.zeros(1, 3, n - 1, n - 1))


def test_forward_rejects_other_input_size():
    net = RegNetNetwork(6, input_size=SMALL, width=0.1)
    with pytest.raises(ValueError, match=r"image must be B×3×64×192"):
        net(*_inputs(1, (64, 200)))
    image, _ = _inputs(1, SMALL)
    with pytest.raises(ValueError, match=r"depth must be B×1×64×192"):
        net(image, torch.zeros(1, 2, *SMALL))


def test_nin_block_relu_placement():
    x = torch.randn(4, 3, 9, 9)
    block = NiNBlock(3, 5, 3, padding=1)
    assert len(block.convs) == 3 and [c.kernel_size for c in block.convs] == [(3, 3), (1, 1), (1, 1)]
    assert (block(x) >= 0).all()
    linear_end = NiNBlock(3, 5, 3, padding=1, final_relu=False)
    assert (linear_end(x) < 0).any()


def test_relu_after_every_layer_but_the_last():
    net = RegNetNetwork(8, input_size=SMALL, width=0.25)
    seen: dict[str, torch.Tensor] = {}
    net.fc1.register_forward_pre_hook(lambda m, args: seen.__setitem__("fc1_in", args[0].clone()))
    net.fc2.register_forward_pre_hook(lambda m, args: seen.__setitem__("fc2_in", args[0].clone()))
    with torch.no_grad():
        out = net(*_inputs(16, SMALL))
    assert (seen["fc1_in"] >= 0).all() and (seen["fc2_in"] >= 0).all()
    assert (seen["fc2_in"] == 0).any()  # ReLU did clip
    assert (out < 0).any() and (out > 0).any()  # the output layer is linear


def test_xavier_initialisation():
    net = RegNetNetwork(8, input_size=SMALL, width=0.5, init="xavier")
    layers = [m for m in net.modules() if isinstance(m, nn.Conv2d | nn.Linear)]
    assert len(layers) == 3 * 3 * 3 + 2
    for layer in layers:
        fan_in, fan_out = nn.init._calculate_fan_in_and_fan_out(layer.weight)
        bound = math.sqrt(6.0 / (fan_in + fan_out))
        w = layer.weight.detach().double()
        assert w.abs().max() <= bound
        if w.numel() >= 2000:  # uniform(-b, b) has std b/√3
            assert abs(w.std().item() / (bound / math.sqrt(3)) - 1) < 0.1, layer
        assert (layer.bias == 0).all()


def test_caffe_xavier_initialisation_is_caffes_xavierfiller():
    """The paper's Xavier (Caffe's XavierFiller, variance_norm FAN_IN): U(±√(3/fan_in)); `xavier` is Glorot's."""
    net = RegNetNetwork(8, input_size=SMALL, width=0.5, init="caffe_xavier")
    for layer in (m for m in net.modules() if isinstance(m, nn.Conv2d | nn.Linear)):
        fan_in, _ = nn.init._calculate_fan_in_and_fan_out(layer.weight)
        bound = math.sqrt(3.0 / fan_in)
        w = layer.weight.detach().double()
        assert w.abs().max() <= bound
        if w.numel() >= 2000:  # uniform(-b, b) has std b/√3 = 1/√fan_in
            assert abs(w.std().item() * math.sqrt(fan_in) - 1) < 0.1, layer
        assert (layer.bias == 0).all()


def test_kaiming_initialisation():
    net = RegNetNetwork(8, input_size=SMALL, width=0.5)
    for layer in (m for m in net.modules() if isinstance(m, nn.Conv2d | nn.Linear)):
        fan_in, _ = nn.init._calculate_fan_in_and_fan_out(layer.weight)
        gain = 1.0 if layer is net.fc2 else math.sqrt(2.0)
        w = layer.weight.detach().double()
        if w.numel() >= 2000:
            assert abs(w.std().item() / (gain / math.sqrt(fan_in)) - 1) < 0.1, layer
        assert (layer.bias == 0).all()


def _fc1_input_rms(init: str | None = None, net: nn.Module | None = None) -> float:
    """fc1's input RMS over the network input's; ``init=None`` builds the default network (no ``init`` passed)."""
    torch.manual_seed(0)
    if net is None:
        net = RegNetNetwork(8, input_size=SMALL, width=0.5, **({} if init is None else {"init": init}))
    seen = {}
    handle = net.fc1.register_forward_pre_hook(lambda _m, args: seen.update(x=args[0]))
    image, depth = _inputs(4, SMALL)
    with torch.no_grad():
        net(image, depth)
    handle.remove()
    return seen["x"].pow(2).mean().sqrt().item() / torch.cat([image, depth], 1).pow(2).mean().sqrt().item()


def test_regression_xavier_init_attenuates_signal_before_fc1():
    # Xavier shrank the signal ~600× by fc1, so from-scratch experts learned nothing for hundreds of steps
    assert _fc1_input_rms("xavier") < 0.05
    assert _fc1_input_rms("caffe_xavier") < 0.05
    assert 0.1 < _fc1_input_rms("kaiming") < 10
    # the fix: Kaiming is the default, of the network and of the LightningModule that builds it
    from regnet_pl.models.regnet import RegNet

    assert inspect.signature(RegNetNetwork.__init__).parameters["init"].default == "kaiming"
    assert inspect.signature(RegNet.__init__).parameters["init"].default == "kaiming"
    assert RegNetNetwork(8, input_size=SMALL, width=0.25).init == "kaiming"
    assert 0.1 < _fc1_input_rms() < 10
    torch.manual_seed(0)
    module = RegNet(input_size=SMALL, width=0.5)
    assert module.hparams.init == "kaiming" and module.network.init == "kaiming"
    assert 0.1 < _fc1_input_rms(net=module.network) < 10


def test_unknown_init_is_refused():
    with pytest.raises(ValueError, match="init must be one of kaiming, xavier, caffe_xavier"):
        RegNetNetwork(8, input_size=SMALL, init="orthogonal")


def test_batch_norm_sits_between_every_convolution_and_its_relu():
    torch.manual_seed(0)
    net = RegNetNetwork(8, input_size=SMALL, width=0.25, norm="batch")
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    norms = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(norms) == len(convs) == 27
    assert [n.num_features for n in norms] == [c.out_channels for c in convs]
    assert not any(isinstance(m, nn.BatchNorm2d) for m in RegNetNetwork(8, input_size=SMALL, width=0.25).modules())
    block = net.rgb[0]
    seen = {}
    # a copy: the in-place ReLU after it overwrites the output
    block.norms[0].register_forward_hook(lambda _m, _a, out: seen.update(x=out.detach().clone()))
    net.train()
    net(*_inputs(8, SMALL))
    # in training every channel before its ReLU has zero mean and unit variance over the batch
    x = seen["x"].double()
    torch.testing.assert_close(x.mean((0, 2, 3)), torch.zeros(x.shape[1], dtype=torch.float64), atol=1e-5, rtol=0)
    torch.testing.assert_close(x.var((0, 2, 3), unbiased=False), torch.ones(x.shape[1], dtype=torch.float64),
                               atol=1e-3, rtol=0)


def test_regression_batch_norm_keeps_every_stream_channel_live_in_training():
    # the CPU benches' RGB stream ended with every channel zero on every image (dead ReLUs); a bias pushed far
    # negative kills a plain stream, while BatchNorm re-centres each channel on the batch
    for norm, live in (("none", False), ("batch", True)):
        torch.manual_seed(0)
        net = RegNetNetwork(8, input_size=SMALL, width=0.25, norm=norm).train()
        with torch.no_grad():
            net.rgb[-1].convs[-1].bias.fill_(-1e3)
            out = net.rgb(_inputs(8, SMALL)[0])
        assert bool((out.amax((0, 2, 3)) > 0).all()) is live, norm


def test_batch_norm_in_eval_mode_treats_each_item_alone():
    torch.manual_seed(0)
    net = RegNetNetwork(8, input_size=SMALL, width=0.25, norm="batch")
    image, depth = _inputs(4, SMALL)
    net.train()
    with torch.no_grad():
        net(image, depth)  # moves the running statistics
    net.eval()
    with torch.no_grad():
        together = net(image, depth)
        alone = torch.cat([net(image[i : i + 1], depth[i : i + 1]) for i in range(4)])
    torch.testing.assert_close(alone, together, rtol=1e-5, atol=1e-5)


def test_batch_norm_block_gradient_float64():
    torch.manual_seed(0)
    block = NiNBlock(2, 3, 3, padding=1, norm="batch").double().train()
    x = torch.randn(4, 2, 5, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(block, (x,), eps=1e-6, atol=1e-6)


def test_batch_norm_network_trains_every_parameter():
    torch.manual_seed(0)
    net = RegNetNetwork(8, input_size=SMALL, width=0.25, norm="batch").train()
    net(*_inputs(4, SMALL)).pow(2).sum().backward()
    grads = {name: p.grad.abs().max().item() for name, p in net.named_parameters()}
    # a bias just before BatchNorm is cancelled by its mean subtraction: no gradient but rounding
    cancelled = {name for name in grads if ".convs." in name and name.endswith("bias")}
    assert all(grads[name] < 1e-3 for name in cancelled)
    assert all(grads[name] > 1e-1 for name in set(grads) - cancelled), grads


def test_unknown_norm_is_refused():
    with pytest.raises(ValueError, match="norm must be one of none, batch, got 'layer'"):
        RegNetNetwork(8, input_size=SMALL, norm="layer")


@pytest.mark.parametrize("norm", ["none", "batch"])
def test_load_rgb_weights_round_trip(tmp_path, norm):
    source = RegNetNetwork(8, input_size=SMALL)
    target = RegNetNetwork(8, input_size=SMALL, norm=norm)
    depth_before = {k: v.clone() for k, v in target.depth.state_dict().items()}
    state = _caffe_state(source)
    state["conv4-1024.weight"] = torch.zeros(1024, 384, 3, 3)  # last NiN block: present but unused
    path = tmp_path / "nin_imagenet.pth"
    torch.save({"state_dict": state}, path)
    target.load_rgb_weights(path, input_convention="rgb_01")
    for key, value in source.rgb.state_dict().items():
        torch.testing.assert_close(target.rgb.state_dict()[key], value, rtol=0, atol=0)
    assert all(n.weight.eq(1).all() for n in target.rgb.modules() if isinstance(n, nn.BatchNorm2d))
    for key, value in target.depth.state_dict().items():
        torch.testing.assert_close(value, depth_before[key], rtol=0, atol=0)


def test_load_rgb_weights_caffe_bgr_255_is_equivalent(tmp_path):
    """Caffe filters on BGR 0–255 input == converted filters on our RGB [0, 1] input (float64 oracle)."""
    g = torch.Generator().manual_seed(1)
    net = RegNetNetwork(6, input_size=SMALL)
    state = _caffe_state(net)
    state["conv1.weight"] = torch.randn(96, 3, 11, 11, generator=g) * 0.01
    path = tmp_path / "nin.pth"
    torch.save(state, path)
    net.load_rgb_weights(path)  # default: caffe_bgr_255
    rgb01 = torch.rand(1, 3, 40, 40, generator=g, dtype=torch.float64)
    bgr255 = rgb01.flip(1) * 255.0
    conv1 = net.rgb[0].convs[0]
    ours = nn.functional.conv2d(rgb01, conv1.weight.double(), conv1.bias.double(), stride=4)
    w, b = state["conv1.weight"].double(), state["conv1.bias"].double()
    caffe = nn.functional.conv2d(bgr255, w, b, stride=4)
    torch.testing.assert_close(ours, caffe, rtol=1e-5, atol=1e-4)


def test_load_rgb_weights_errors(tmp_path):
    full = _caffe_state(RegNetNetwork(6, input_size=SMALL))
    narrow = RegNetNetwork(6, input_size=SMALL, width=0.5)
    path = tmp_path / "nin.pth"
    torch.save(full, path)
    shapes = r"conv1.weight has shape \(96, 3, 11, 11\).*expects \(48, 3, 11, 11\).*width=1"
    with pytest.raises(ValueError, match=shapes):
        narrow.load_rgb_weights(path)

    net = RegNetNetwork(6, input_size=SMALL)
    torch.save({k: v for k, v in full.items() if k != "cccp4.bias"}, path)
    with pytest.raises(ValueError, match=r"missing NiN ImageNet keys \['cccp4.bias'\]"):
        net.load_rgb_weights(path)
    torch.save({f"features.{k}": v for k, v in full.items()}, path)
    with pytest.raises(ValueError, match=r"features\.cccp1"):  # the message shows the file's keys
        net.load_rgb_weights(path)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        net.load_rgb_weights(tmp_path / "nope.pth")
    (tmp_path / "junk.pth").write_text("not a checkpoint")
    # regression: torch's paragraphs advising weights_only=False (which would run the file's code) came with it
    with pytest.raises(ValueError, match=r"junk.pth: not a torch weights file \(a YAML or other text file\?\); "
                                         r"model.rgb_weights takes a `regnet pretrain-rgb` file") as err:
        net.load_rgb_weights(tmp_path / "junk.pth")
    assert "weights_only" not in str(err.value)
    scripted = tmp_path / "expert.pt"
    torch.jit.save(torch.jit.script(nn.Linear(2, 2)), scripted)
    with pytest.raises(ValueError, match=r"expert.pt: a TorchScript program \(regnet export\?\), not a weights"):
        net.load_rgb_weights(scripted)
    torch.save({"state_dict": {"network.fc1.weight": torch.zeros(1)}, "hyper_parameters": {}}, path)
    with pytest.raises(ValueError, match="a checkpoint of a RegNet fit: resume it with --ckpt_path"):
        net.load_rgb_weights(path)
    with pytest.raises(ValueError, match="input_convention"):
        net.load_rgb_weights(path, input_convention="bgr")
