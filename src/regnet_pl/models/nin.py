"""RegNet's network: two Network-in-Network streams, NiN feature matching, two FC layers.

Layout (channel counts at ``width=1``, ``depth_width=0.5``; spatial sizes for a 375×1242 input)::

    RGB   3 → NiN11/4 96 → pool → NiN5 256 → pool → NiN3 384   ─┐  384×23×77
    depth 1 → NiN11/4 48 → pool → NiN5 128 → pool → NiN3 192   ─┤  192×23×77
                                                       concat ─┘  576×23×77
    matching  NiN3/2 512 → NiN3/2 512 → NiN3/2 512                 512×3×10
    regression  flatten → FC 512 → FC D                            D = 6 | 7 | 8

* The RGB stream is the NiN ImageNet model of Lin et al. (Caffe ``nin_imagenet``: conv1 11×11/4,
  cccp1, cccp2, pool0 3/2, conv2 5×5 pad 2, cccp3, cccp4, pool2 3/2, conv3 3×3 pad 1, cccp5, cccp6)
  without its last block (pool3, dropout, conv4-1024, cccp7-1024, cccp8-1024, global average pool),
  as the paper says. Pools use Caffe's ceil rounding so feature sizes match the Caffe model.
* The depth stream has the same shape with ``depth_width`` times the channels ("kept symmetrically
  but with a fewer number of feature channels", Sec. III-B), learned from scratch.
* Feature matching (paper Fig. 2 is not available in text, so this part is our choice): three NiN
  blocks whose 3×3 convolution has stride 2. Stride instead of max pools keeps the network's minimum
  input small (23 px, set by the NiN stream) so CPU-scale inputs work; downsampling three times
  keeps the flattened FC input at 512×3×10 for KITTI-size inputs (7.9 M FC weights instead of
  126 M at stride 32), in the spirit of the paper's "low-memory network"; flattening rather than
  global pooling keeps where in the image features matched, which the regression needs.
* ReLU follows every layer except the final FC layer, whose output is the raw representation.
* Normalisation (``norm``): ``"none"`` (default) is the paper's NiN, which has none. ``"batch"`` puts a
  BatchNorm2d between every convolution and its ReLU, a departure from the paper: it keeps every ReLU's input
  centred, so a stream's channels cannot all go negative on every image (the dead RGB stream of the CPU
  benchmarks; with it the accuracy bench's cascade uses the camera, README).
* ReLU placement: the paper adds one "after each convolutional layer but the last"; we read "the last"
  as the network's last layer (fc2), so the last fusion convolution has a ReLU too.
* Initialisation (``init``), biases zero (:class:`~regnet_pl.models.regnet.RegNet` then sets fc2's bias to the
  encoded identity, "no decalibration", not the paper's zero): ``"kaiming"`` (default) draws every weight
  followed by a ReLU from He et al.'s N(0, 2/fan_in) and the final FC layer from N(0, 1/fan_in), so
  activations keep their scale through the 18 convolutions and 2 FC layers of a path; ``"caffe_xavier"`` is
  the paper's (Caffe's XavierFiller with its default fan-in norm: U(±√(3/fan_in)), variance 1/fan_in, no ReLU
  gain); ``"xavier"`` is PyTorch's (Glorot uniform, variance 2/(fan_in + fan_out)). Without the ReLU gain both
  shrink the signal at every layer: at init, fc1's input has 0.99× the network input's RMS with ``"kaiming"``,
  1.1e-3× with ``"caffe_xavier"`` and 3.6e-4× with ``"xavier"`` (``cpu_small``; 1.8×, 3.5e-3×, 5.8e-4× at full
  size). Trained from scratch at e4's range (800 steps, ``cpu_small``, lr 1e-4, one run each), ``"xavier"``
  stayed at the constant prediction's val/loss (1.9) until step 400, while ``"caffe_xavier"`` and
  ``"kaiming"`` had left it by then (1.48, 1.45); all three then learned the rotation (MAE 0.96° →
  0.57-0.64°), none the translation. :meth:`RegNetNetwork.load_rgb_weights` then overwrites the RGB stream
  with NiN ImageNet weights.

Tensors: image B×3×H×W (RGB), depth B×1×H×W (inverse depth, 1/m), both already mean-adjusted; output
B×D float. The FC input size depends on the input size, so a network is built for one (H, W).
"""

from __future__ import annotations

import os
import warnings
import zipfile
from collections.abc import Mapping

import torch
from torch import nn
from torch.nn import functional as F

# Caffe layer names of the kept NiN ImageNet blocks, in order: (k×k conv, 1×1, 1×1) per block.
CAFFE_RGB_LAYERS: tuple[tuple[str, str, str], ...] = (
    ("conv1", "cccp1", "cccp2"),
    ("conv2", "cccp3", "cccp4"),
    ("conv3", "cccp5", "cccp6"),
)
INPUT_CONVENTIONS: tuple[str, ...] = ("caffe_bgr_255", "rgb_01")
INITS: tuple[str, ...] = ("kaiming", "xavier", "caffe_xavier")
NORMS: tuple[str, ...] = ("none", "batch")


def init_weight(weight: torch.Tensor, init: str, relu_follows: bool = True) -> None:
    """Draw a convolution's or FC layer's weight in place by ``init`` (one of :data:`INITS`)."""
    if init == "xavier":
        nn.init.xavier_uniform_(weight)
    elif init == "caffe_xavier":
        # kaiming_uniform_ without gain is U(±√(3/fan_in)), Caffe's XavierFiller (variance_norm FAN_IN)
        nn.init.kaiming_uniform_(weight, mode="fan_in", nonlinearity="linear")
    else:
        nn.init.kaiming_normal_(weight, mode="fan_in", nonlinearity="relu" if relu_follows else "linear")

# (out_channels, kernel, stride, padding) of the three NiN ImageNet blocks kept per stream.
_STREAM_BLOCKS: tuple[tuple[int, int, int, int], ...] = ((96, 11, 4, 0), (256, 5, 1, 2), (384, 3, 1, 1))
# Feature matching: this many NiN blocks with a (kernel, stride, padding) = (3, 2, 1) first convolution.
_FUSION_BLOCKS = 3
_FUSION_CONV: tuple[int, int, int] = (3, 2, 1)


def _scaled(channels: int, multiplier: float) -> int:
    return max(1, int(round(channels * multiplier)))


_TAKES = ("model.rgb_weights takes a `regnet pretrain-rgb` file or converted NiN ImageNet weights "
          "(docs/pretrained.md)")


class NiNBlock(nn.Module):
    """One k×k convolution followed by ``n_1x1`` 1×1 convolutions, ReLU after each.

    ``final_relu=False`` leaves the last convolution linear (for a block that ends a network).
    ``norm="batch"``: BatchNorm2d between each convolution and its ReLU (module docstring).
    """

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel: int,
        stride: int = 1,
        padding: int = 0,
        n_1x1: int = 2,
        final_relu: bool = True,
        norm: str = "none",
    ) -> None:
        super().__init__()
        if n_1x1 < 0:
            raise ValueError(f"n_1x1 must be >= 0, got {n_1x1}")
        _check_norm(norm)
        # convolutions keep their bias under BatchNorm (which cancels it) so NiN ImageNet files still load
        convs = [nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=padding)]
        convs += [nn.Conv2d(out_ch, out_ch, 1) for _ in range(n_1x1)]
        self.convs = nn.ModuleList(convs)
        self.norms = nn.ModuleList(nn.BatchNorm2d(out_ch) for _ in convs) if norm == "batch" else None
        self.final_relu = final_relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.convs) - 1
        for i, conv in enumerate(self.convs):
            x = conv(x)
            if self.norms is not None:
                x = self.norms[i](x)
            if i < last or self.final_relu:
                # in place is safe: neither a convolution's nor BatchNorm's backward needs its output
                x = F.relu(x, inplace=True)
        return x


def _check_norm(norm: str) -> None:
    if norm not in NORMS:
        raise ValueError(f"norm must be one of {', '.join(NORMS)}, got {norm!r}")


def nin_stream(in_ch: int, multiplier: float, norm: str = "none") -> nn.Sequential:
    """One stream: the three NiN ImageNet blocks (max pools between), ``multiplier`` × their channels."""
    layers: list[nn.Module] = []
    ch = in_ch
    for i, (out, k, s, p) in enumerate(_STREAM_BLOCKS):
        if i > 0:
            layers.append(nn.MaxPool2d(3, stride=2, ceil_mode=True))
        out = _scaled(out, multiplier)
        layers.append(NiNBlock(ch, out, k, s, p, norm=norm))
        ch = out
    return nn.Sequential(*layers)


def _layer_plan() -> list[tuple[str, int, int, int]]:
    """(kind, kernel, stride, padding) of every size-changing layer, input to FC (1×1 convs omitted)."""
    plan: list[tuple[str, int, int, int]] = []
    for i, (_, k, s, p) in enumerate(_STREAM_BLOCKS):
        if i > 0:
            plan.append(("pool", 3, 2, 0))
        plan.append(("conv", k, s, p))
    plan += [("conv", *_FUSION_CONV)] * _FUSION_BLOCKS
    return plan


def _spatial_out(n: int) -> int:
    """Feature-map length of one input axis of ``n`` pixels at the FC input; 0 if ``n`` is too small."""
    for kind, k, s, p in _layer_plan():
        if kind == "conv":
            n = (n + 2 * p - k) // s + 1
        else:  # max pool with Caffe's (ceil) rounding; its last window must start inside the input
            out = -(-(n + 2 * p - k) // s) + 1
            n = out - 1 if (out - 1) * s >= n + p else out
        if n < 1:
            return 0
    return n


def rgb_convs(stream: nn.Sequential) -> dict[str, nn.Conv2d]:
    """The convolutions of an RGB stream (:func:`nin_stream`) by Caffe NiN ImageNet layer name."""
    blocks = [m for m in stream if isinstance(m, NiNBlock)]
    return {
        name: conv
        for names, block in zip(CAFFE_RGB_LAYERS, blocks, strict=True)
        for name, conv in zip(names, block.convs, strict=True)
    }


STREAMS: tuple[str, ...] = ("rgb", "depth")  # RegNetNetwork's two stream attributes


def stream_channels(stream: nn.Module) -> int:
    """Output channels of a :func:`nin_stream` (those of its last convolution)."""
    return [m for m in stream.modules() if isinstance(m, nn.Conv2d)][-1].out_channels


def min_input_size() -> int:
    """Smallest input side in pixels (height and width alike) the network accepts, for any width."""
    n = 1
    while _spatial_out(n) < 1:
        n += 1
    return n


def feature_size(height: int, width: int) -> tuple[int, int]:
    """(h, w) of the feature-matching output (the FC input grid) for a height × width input."""
    return _spatial_out(height), _spatial_out(width)


def check_input_size(height: int, width: int, key: str = "input_size") -> None:
    """Raise ValueError naming ``key`` and the size if height × width is below :func:`min_input_size`."""
    minimum = min_input_size()
    if height < minimum or width < minimum:
        raise ValueError(
            f"{key} (height, width) = ({height}, {width}) is smaller than the network's minimum of "
            f"{minimum}×{minimum} pixels (its NiN layers need at least that much input)"
        )


class RegNetNetwork(nn.Module):
    """RegNet's CNN: RGB + depth NiN streams, NiN feature matching, two FC layers (module docstring).

    representation_dim: output size D (6 euler / euler_range, 7 quaternion, 8 dual quaternion).
    input_size: (height, width) in pixels the network is built for; each >= :func:`min_input_size`.
    width: multiplier on every channel count and the FC width (1.0 = the paper's NiN); smaller values
        give CPU-scale variants. NiN ImageNet weights only fit ``width=1``.
    depth_width: depth-stream channels relative to the RGB stream's.
    fusion_channels, fc_hidden: feature-matching channels and hidden FC size at ``width=1``.
    init: weight initialisation, one of :data:`INITS` (module docstring).
    norm: normalisation after each convolution, one of :data:`NORMS` (module docstring).
    """

    def __init__(
        self,
        representation_dim: int,
        input_size: tuple[int, int] = (375, 1242),
        width: float = 1.0,
        depth_width: float = 0.5,
        fusion_channels: int = 512,
        fc_hidden: int = 512,
        init: str = "kaiming",
        norm: str = "none",
    ) -> None:
        super().__init__()
        if init not in INITS:
            raise ValueError(f"init must be one of {', '.join(INITS)}, got {init!r}")
        if representation_dim < 1:
            raise ValueError(f"representation_dim must be >= 1, got {representation_dim}")
        if not width > 0:
            raise ValueError(f"width must be > 0, got {width}")
        if not depth_width > 0:
            raise ValueError(f"depth_width must be > 0, got {depth_width}")
        self.input_size = (int(input_size[0]), int(input_size[1]))

        self.rgb = nin_stream(3, width, norm)
        self.depth = nin_stream(1, width * depth_width, norm)
        rgb_ch = _scaled(_STREAM_BLOCKS[-1][0], width)
        depth_ch = _scaled(_STREAM_BLOCKS[-1][0], width * depth_width)
        fusion_ch = _scaled(fusion_channels, width)
        blocks: list[nn.Module] = []
        ch = rgb_ch + depth_ch
        for _ in range(_FUSION_BLOCKS):
            blocks.append(NiNBlock(ch, fusion_ch, *_FUSION_CONV, norm=norm))
            ch = fusion_ch
        self.matching = nn.Sequential(*blocks)

        check_input_size(*self.input_size)
        fh, fw = feature_size(*self.input_size)
        hidden = _scaled(fc_hidden, width)
        self.fc1 = nn.Linear(fusion_ch * fh * fw, hidden)
        self.fc2 = nn.Linear(hidden, representation_dim)
        self.init = init
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Weights by ``self.init`` (module docstring), zero biases, BatchNorm at identity."""
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.reset_parameters()
            if isinstance(m, nn.Conv2d | nn.Linear):
                init_weight(m.weight, self.init, relu_follows=m is not self.fc2)  # fc2: the one without
                nn.init.zeros_(m.bias)

    def forward(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """image B×3×H×W, depth B×1×H×W (mean-adjusted), (H, W) = ``input_size`` → B×D raw output."""
        h, w = self.input_size
        for name, x, channels in (("image", image, 3), ("depth", depth, 1)):
            if x.ndim != 4 or x.shape[1] != channels or tuple(x.shape[-2:]) != (h, w):
                raise ValueError(
                    f"{name} must be B×{channels}×{h}×{w} (the network's input_size), got {tuple(x.shape)}"
                )
        x = torch.cat([self.rgb(image), self.depth(depth)], dim=1)
        x = self.matching(x)
        x = F.relu(self.fc1(torch.flatten(x, 1)), inplace=True)
        return self.fc2(x)

    def load_rgb_weights(self, path: str | os.PathLike[str], input_convention: str | None = None) -> None:
        """Load NiN ImageNet weights into the RGB stream from a local file (never downloads).

        The file is a ``torch.save``-d mapping (optionally under a ``"state_dict"`` key) with Caffe
        ``nin_imagenet`` layer names: ``conv1.weight`` 96×3×11×11, ``conv1.bias`` 96,
        ``cccp1.*``/``cccp2.*`` 96×96×1×1, ``conv2.weight`` 256×96×5×5, ``cccp3.*``/``cccp4.*``
        256×256×1×1, ``conv3.weight`` 384×256×3×3, ``cccp5.*``/``cccp6.*`` 384×384×1×1 (each with a
        ``.bias``). Keys of the final classification block (``conv4-1024``, ``cccp7-1024``,
        ``cccp8-1024``) and any other extra keys are ignored.

        input_convention: ``"caffe_bgr_255"`` (the released Caffe model: BGR channel order, pixel values
        0–255) reverses conv1's input channels and scales them by 255 so the filters act identically
        on this model's RGB [0, 1] input; ``"rgb_01"`` copies the weights unchanged. ``None``: the file's
        own ``input_convention`` entry (files written by :mod:`regnet_pl.pretext` say ``"rgb_01"``), else
        ``"caffe_bgr_255"``.
        Raises FileNotFoundError for a missing file and ValueError for a missing key or a shape that
        does not match (the RGB stream only matches at ``width=1``).
        """
        if input_convention is not None and input_convention not in INPUT_CONVENTIONS:
            raise ValueError(f"input_convention must be one of {INPUT_CONVENTIONS}, got {input_convention!r}")
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"NiN ImageNet weights file not found: {path}")
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as archive:
                scripted = any(n.endswith("/constants.pkl") for n in archive.namelist())
            if scripted:
                raise ValueError(f"{path}: a TorchScript program (regnet export?), not a weights file; {_TAKES}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's about TorchScript archives: said above
            try:
                state = torch.load(path, map_location="cpu", weights_only=True)
            except Exception:  # noqa: BLE001 - torch raises several types for a non-torch file, and its text advises
                # weights_only=False, which would run the file's code
                raise ValueError(f"{path}: not a torch weights file (a YAML or other text file?); {_TAKES}") from None
        if isinstance(state, Mapping) and "hyper_parameters" in state and "state_dict" in state:
            raise ValueError(f"{path}: a checkpoint of a RegNet fit: resume it with --ckpt_path, or start a fit from "
                             "its weights with regnet experts --fine-tune-from or InitFromCheckpoint; " + _TAKES)
        trained_on = state.get("input_size") if isinstance(state, Mapping) else None
        if isinstance(trained_on, list | tuple) and tuple(trained_on) != self.input_size:
            # the filters learned the scale of that input: at another scale they see other structure sizes
            warnings.warn(f"{path}: pretrained on a {trained_on[0]}×{trained_on[1]} input (height×width), this "
                          f"network takes {self.input_size[0]}×{self.input_size[1]}: pretrain with this fit's "
                          "data.crop and data.scale", stacklevel=2)
        # a pretrain-rgb file says its width; NiN ImageNet's is 1
        width_hint = (f"the file was pretrained at width {state['width']:g} (model.width must match)"
                      if isinstance(state, Mapping) and isinstance(state.get("width"), int | float)
                      else "NiN ImageNet weights need width=1")
        if input_convention is None:
            own = state.get("input_convention") if isinstance(state, Mapping) else None
            if own is not None and own not in INPUT_CONVENTIONS:
                raise ValueError(f"{path}: input_convention must be one of {INPUT_CONVENTIONS}, got {own!r}")
            input_convention = own or "caffe_bgr_255"
        if isinstance(state, Mapping) and isinstance(state.get("state_dict"), Mapping):
            state = state["state_dict"]
        if not isinstance(state, Mapping):
            raise ValueError(
                f"{path}: expected a mapping of layer names to tensors, got {type(state).__name__}"
            )

        convs = rgb_convs(self.rgb)
        expected = {f"{n}.{p}": getattr(c, p) for n, c in convs.items() for p in ("weight", "bias")}
        missing = [k for k in expected if k not in state]
        if missing:
            layers = ", ".join(name for names in CAFFE_RGB_LAYERS for name in names)
            have = sorted(str(k) for k in state)[:8]
            raise ValueError(
                f"{path}: missing NiN ImageNet keys {missing}; expected Caffe layer names ({layers}), "
                f"each with .weight and .bias; the file's keys include {have}"
            )
        for key, param in expected.items():
            value = state[key]
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != tuple(param.shape):
                got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                raise ValueError(
                    f"{path}: {key} has shape {got}, the RGB stream expects {tuple(param.shape)} ({width_hint})"
                )
        with torch.no_grad():
            for key, param in expected.items():
                value = state[key].to(dtype=param.dtype)
                if key == "conv1.weight" and input_convention == "caffe_bgr_255":
                    value = value.flip(1) * 255.0
                param.copy_(value)
