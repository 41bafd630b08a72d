"""``regnet export``: trained experts, or a whole cascade, as programs that need nothing but torch.

Formats: ``export`` (the default: ``torch.export``, a ``.pt2`` file: ``torch.export.load(path).module()``),
``torchscript`` (``torch.jit.trace``, a ``.pt`` file: ``torch.jit.load(path)``; torch deprecates torch.jit,
kept for libtorch C++ programs) and, with the ``onnx`` extra (onnx + onnxscript, used by torch's ONNX
exporter), ``onnx`` (``.onnx``, opset 18, for any ONNX runtime).
The batch size (and for the cascade the number of points) is dynamic; everything else is fixed. A program
runs on the device it was exported on (``--device``): tracing records where tensors are created.

**One expert** (:class:`ExpertProgram`), per file ``<name>.{pt,pt2,onnx}``:

* inputs ``image`` B×3×h×w float32, RGB in [0, 1], and ``depth`` B×1×h×w float32, inverse depth (1/m,
  0 = no point), at the expert's network size (h, w) — exactly as the cascade makes them: the cropped
  image resized by ``scale`` with ``cv2.resize(..., INTER_AREA)``; the LiDAR points projected with the
  current calibration at network size (z-buffer, points nearer than ``min_depth`` dropped) and densified
  by a ``densify_kernel`` max pool. Not mean-adjusted: the training statistics are applied inside.
* outputs ``output`` B×D float32 (the raw representation) and ``phi`` B×4×4 float64, the decoded
  decalibration φ̂ (LiDAR frame); the corrected calibration is ``T_init · inverse(φ̂)``.

**The whole cascade** (:class:`CascadeProgram`, ``--whole-cascade``), ``cascade.{pt,pt2,onnx}``: every
stage re-projects the points with the current estimate in torch (the z-buffer is one
``scatter_reduce(amax)``), densifies, runs its expert and composes. It needs one network scale for all
experts (one image input). Inputs ``image`` B×3×h×w float32 [0, 1] (as above), ``points`` B×N×C float32
(LiDAR frame, metres, C = 3 or 4, zero-padded), ``valid`` B×N bool (False = padding), ``K`` B×3×3 float64
(intrinsics of the crop, pixels; scaled inside), ``T_init`` B×4×4 float64 → ``T`` (S+1)×B×4×4 float64:
``T[0] = T_init``, ``T[k]`` after stage k (as :class:`regnet_pl.cascade.CascadeResult.T`).

Beside every program a ``<file>.json`` (e.g. ``stage5_1deg_0.1m.onnx.json``) states its inputs, outputs,
representation, range, f, input size, preprocessing, normalisation, the torch version, its SHA-256, and the
largest difference between the file, loaded back, and the model it came from on random inputs (for the
cascade: of each stage, started from the program's own estimate before it, with the end-to-end difference
beside it). Files are written under a temporary name and renamed. The programs check their inputs' shapes
and dtypes (a uint8 0-255 image is refused); they cannot raise on values, so where :meth:`Cascade.run` refuses a
frame or warns that its estimate means nothing, they answer NaN for that frame (the others of a batch are
unaffected): an expert's ``phi`` is NaN for an all-zero ``depth`` (no point in view), and the cascade's ``T[1:]``
is NaN for a NaN or non-rigid ``T_init`` (to :func:`regnet_pl.geometry.check_rigid`'s ``atol=1e-4``) and from
the first stage that sees no point (all padding, a ``T_init`` in mm). A handful of points in view still gives
a number: count them yourself as ``regnet calibrate`` does (``--min-points``).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib.util
import json
import logging
import math
import os
import shutil
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from regnet_pl.cascade import Cascade, Expert
from regnet_pl.data.files import atomic_write_text, byte_size, check_output_path, sha256_file
from regnet_pl.exits import program, say_error, terminated_as_exit
from regnet_pl.geometry import decode, se3_inverse
from regnet_pl.runtime import LEAFSPEC_WARNING, resolve_device
from regnet_pl.tracking import provenance

__all__ = [
    "FORMATS",
    "CascadeProgram",
    "ExportCheckError",
    "ExpertProgram",
    "export_cascade",
    "export_expert",
    "load_program",
    "main",
    "pixel_map",
    "project_inverse_depth_torch",
]

FORMATS = {"torchscript": ".pt", "export": ".pt2", "onnx": ".onnx"}
LOADERS = {
    "torchscript": "torch.jit.load(path)",
    "export": "torch.export.load(path).module()",
    "onnx": "onnxruntime.InferenceSession(path) (or any ONNX runtime)",
}
ONNX_OPSET = 18  # ScatterElements with reduction="max", the cascade's z-buffer
FORMAT_VERSION = 1
VERIFY_ATOL = 1e-4
# what a program's .json says of its image and K: a caller feeding the distorted image, another window or the
# uncropped image's K gets an estimate without an error (the loaders undistort, crop and shift K: data.crop)
CROP_WINDOW = ("cropped to crop [ch, cw]: rows IH - ch to IH - 1 and columns left to left + cw - 1 of the IH×IW "
               "image, left = floor((IW - cw) / 2) (bottom-aligned, centred horizontally)")
K_OF_CROP = "the undistorted IH×IW image's K with cx - left and cy - (IH - ch), the crop window of image"


class ExportCheckError(RuntimeError):
    """A written program does not compute what the model does (it is not kept)."""


# ------------------------------------------------------------------------------------------- checks
# A program's user feeds it by hand. Python checks of shapes and dtypes vanish when torch.jit.trace records a
# forward, and torch.export keeps its shape guards but no dtype check: a uint8 0-255 image or a wrong image
# size ran and gave a meaningless calibration. TorchScript keeps what a scripted function raises; torch.export
# keeps aten._assert_tensor_metadata (ONNX runtimes check dtypes and sizes themselves).


@torch.jit.script
def _check_image(image: Tensor, channels: int, h: int, w: int, name: str) -> Tensor:
    if image.dim() != 4 or image.size(1) != channels or image.size(2) != h or image.size(3) != w:
        raise ValueError(f"{name} must be B×{channels}×{h}×{w}, got {image.size()}")
    if image.dtype != torch.float32:
        raise ValueError(f"{name} must be float32 ({'RGB in [0, 1]' if channels == 3 else 'inverse depth, 1/m'}), "
                         "got another dtype (a uint8 0-255 image? divide it by 255)")
    return image


@torch.jit.script
def _check_cascade_inputs(image: Tensor, points: Tensor, valid: Tensor, K: Tensor, T_init: Tensor, h: int,
                          w: int) -> Tensor:
    image = _check_image(image, 3, h, w, "image")
    B = image.size(0)
    if points.dim() != 3 or points.size(0) != B or points.size(2) < 3 or points.size(2) > 4:
        raise ValueError(f"points must be B×N×3 or B×N×4 with B = {B} (the image's), got {points.size()}")
    if points.dtype != torch.float32:
        raise ValueError("points must be float32 (LiDAR frame, metres)")
    if valid.size() != points.size()[:2] or valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool B×N mask like points, got {valid.size()}")
    if K.size() != [B, 3, 3] or T_init.size() != [B, 4, 4]:
        raise ValueError(f"K must be B×3×3 and T_init B×4×4 with B = {B}, got {K.size()} and {T_init.size()}")
    if K.dtype != torch.float64 or T_init.dtype != torch.float64:
        raise ValueError("K and T_init must be float64 (pixels; LiDAR → camera, metres), as torch.export's and "
                         "ONNX's programs take them")
    return image


def _assert_dtype(x: Tensor, dtype: torch.dtype) -> None:
    """A dtype check that torch.export keeps in the program ("Tensor dtype mismatch! Expected: Float, ...")."""
    torch.ops.aten._assert_tensor_metadata.default(x, dtype=dtype)


# ------------------------------------------------------------------------------------------ modules


class ExpertProgram(nn.Module):
    """A RegNet expert for deployment: mean adjustment, network, decode — plain torch, no Lightning.

    ``forward(image, depth) → (output B×D float32, phi B×4×4 float64)``; see the module docstring.
    """

    def __init__(self, model: Any) -> None:
        super().__init__()
        hp = model.hparams
        self.network = copy.deepcopy(model.network)
        self.register_buffer("rgb_mean", model.rgb_mean.detach().clone().view(1, 3, 1, 1))
        self.register_buffer("depth_mean", model.depth_mean.detach().clone().view(1, 1, 1, 1))
        self.representation = str(hp.representation)
        self.max_rotation_deg = float(hp.max_rotation_deg)
        self.max_translation_m = float(hp.max_translation_m)
        self.f = float(hp.f)
        self.input_size = (int(hp.input_size[0]), int(hp.input_size[1]))
        self.eval().requires_grad_(False)

    def forward(self, image: Tensor, depth: Tensor) -> tuple[Tensor, Tensor]:
        h, w = self.input_size
        if torch.jit.is_tracing():
            image = _check_image(image, 3, h, w, "image")
            depth = _check_image(depth, 1, h, w, "depth")
        else:
            _assert_dtype(image, torch.float32)
            _assert_dtype(depth, torch.float32)
        output = self.network(image - self.rgb_mean, depth - self.depth_mean)
        phi = decode(
            output.double(), self.representation, self.max_rotation_deg, self.max_translation_m, self.f
        )
        # an all-zero depth image (no LiDAR point in view: a T in mm, all padding) still gave a plausible φ̂; a
        # program cannot raise on values, so it answers NaN (Cascade.run warns, regnet calibrate drops the frame)
        return output, torch.where((depth.amax(dim=(1, 2, 3)) > 0)[:, None, None], phi, math.nan)


def _rigid(T: Tensor, atol: float = 1e-4) -> Tensor:
    """B bool: whether each of the B×4×4 ``T`` is a rigid transform, as :func:`regnet_pl.geometry.check_rigid`
    with ``atol`` (what :meth:`Cascade.run` accepts) decides it — finite, last row [0, 0, 0, 1], R·Rᵀ = I to
    10·atol, det R > 0 — in element-wise ops and reductions that every format keeps."""
    R = T[:, :3, :3]
    eye = torch.eye(4, dtype=T.dtype, device=T.device)
    # torch.allclose(a, b, atol): |a - b| <= atol + 1e-5·|b|
    bottom = ((T[:, 3] - eye[3]).abs() - atol - 1e-5 * eye[3]).amax(1) <= 0
    orthonormal = ((R @ R.mT - eye[:3, :3]).abs() - 10 * atol - 1e-5 * eye[:3, :3]).amax((1, 2)) <= 0
    det = (R[:, 0, 0] * (R[:, 1, 1] * R[:, 2, 2] - R[:, 1, 2] * R[:, 2, 1])
           - R[:, 0, 1] * (R[:, 1, 0] * R[:, 2, 2] - R[:, 1, 2] * R[:, 2, 0])
           + R[:, 0, 2] * (R[:, 1, 0] * R[:, 2, 1] - R[:, 1, 1] * R[:, 2, 0]))
    return (T.abs().amax((1, 2)) < math.inf) & bottom & orthonormal & (det > 0)


def pixel_map(image_size: tuple[int, int]) -> Tensor:
    """5×3 float64 ``G`` of :func:`regnet_pl.projection._weights`: rows X', Y', Z (loose field-of-view test)
    and X + Z/2, Y + Z/2 (pixel) from the homogeneous pixel coordinates (X, Y, Z) = K·T·x."""
    H, W = image_size
    cu, cv, hu, hv = (W - 1) / 2, (H - 1) / 2, W / 2 + 1, H / 2 + 1
    return torch.tensor(
        [[1 / hu, 0, -cu / hu], [0, 1 / hv, -cv / hv], [0, 0, 1], [1, 0, 0.5], [0, 1, 0.5]],
        dtype=torch.float64,
    )


def _projection_weights(K: Tensor, T: Tensor, G: Tensor, channels: int) -> Tensor:
    """B×5×(C+1) float64: the affine maps of :func:`regnet_pl.projection._weights`, in torch."""
    M = K.double() @ T.double()[:, :3, :]
    linear = G @ M[:, :, :3]
    zeros = [torch.zeros_like(linear[:, :, :1])] * (channels - 3)  # the reflectance column
    return torch.cat([linear, *zeros, (M[:, :, 3] @ G.T).unsqueeze(-1)], dim=-1)


def project_inverse_depth_torch(
    points: Tensor,
    valid: Tensor,
    K: Tensor,
    T_cam_velo: Tensor,
    image_size: tuple[int, int],
    min_depth: float,
    grid: Tensor | None = None,
) -> Tensor:
    """B×H×W sparse inverse depth (1/m) — :func:`regnet_pl.projection.project_inverse_depth` for export.

    The same arithmetic (loose field-of-view test, ``floor(u + 0.5)`` pixels, amax z-buffer), but in torch
    only and without compaction: every point goes through the z-buffer, rejected ones with index 0 and
    value 0, so no shape depends on the data. points B×N×C float32 (LiDAR, metres), valid B×N bool,
    K B×3×3, T_cam_velo B×4×4; ``grid``: :func:`pixel_map` of ``image_size`` (made here if not given).
    The same point lands in each pixel; its inverse depth may differ in the last float32 bit (the BLAS
    kernels sum in an order that depends on the matrix shape and the CPU), and a pixel-boundary rounding
    may differ in a few pixels of ~50 000 at KITTI's full size.
    """
    B, _, C = points.shape
    H, W = image_size
    G = pixel_map(image_size).to(K.device) if grid is None else grid
    A = _projection_weights(K, T_cam_velo, G, C).to(points.dtype)
    rows = torch.bmm(A[:, :, :C], points.mT).add_(A[:, :, C:])  # B×5×N: X', Y', Z, X + Z/2, Y + Z/2
    Z = rows[:, 2]
    keep = (Z >= rows[:, :2].abs().amax(1).clamp(min=min_depth)) & valid
    cr = torch.floor(rows[:, 3:] / Z.unsqueeze(1))
    col, row = cr[:, 0], cr[:, 1]
    ok = keep & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    batch = torch.arange(B, device=points.device).unsqueeze(1)
    flat = torch.where(ok, (batch * H + row.long()) * W + col.long(), 0).reshape(-1)
    inv = torch.where(ok, 1 / Z, 0).reshape(-1)
    return inv.new_zeros(B * H * W).scatter_reduce(0, flat, inv, reduce="amax").view(B, H, W)


class CascadeProgram(nn.Module):
    """The whole cascade with its re-projection in torch: ``forward(image, points, valid, K, T_init) → T``.

    Built from a :class:`~regnet_pl.cascade.Cascade` of RegNet experts sharing one network scale.
    """

    def __init__(self, cascade: Cascade) -> None:
        super().__init__()
        scales = {e.preprocessing.scale for e in cascade.experts}
        if len(scales) != 1:
            raise ValueError(
                f"{cascade.source}: the experts use the network scales {sorted(scales)}; a "
                f"whole-cascade program takes one image, so all experts must share the scale "
                f"(export the experts one by one instead)"
            )
        if cascade.crop is None:
            raise ValueError(
                f"{cascade.source}: the experts state no crop; a whole-cascade program needs "
                f"the crop to fix its network size"
            )
        self.scale = scales.pop()
        self.crop = cascade.crop
        self.image_size = cascade.experts[0].preprocessing.network_size(cascade.crop)
        self.stages = nn.ModuleList(ExpertProgram(e.model) for e in cascade.experts)
        self.kernels = [e.preprocessing.densify_kernel for e in cascade.experts]
        self.min_depths = [e.preprocessing.min_depth for e in cascade.experts]
        # regnet_pl.data.datamodule.scale_intrinsics: K' = diag(sx, sy, 1)·K with each axis's ratio of the
        # rounded network size to the crop, centres shift by (s - 1)/2
        sy, sx = (n / c for n, c in zip(self.image_size, self.crop, strict=True))
        self.register_buffer("k_scale", torch.diag(torch.tensor([sx, sy, 1.0], dtype=torch.float64)))
        shift = torch.zeros(3, 3, dtype=torch.float64)
        shift[0, 2], shift[1, 2] = 0.5 * sx - 0.5, 0.5 * sy - 0.5
        self.register_buffer("k_shift", shift)
        self.register_buffer("grid", pixel_map(self.image_size))
        self.register_buffer("xyz", torch.arange(3))
        self.eval().requires_grad_(False)

    def forward(self, image: Tensor, points: Tensor, valid: Tensor, K: Tensor, T_init: Tensor) -> Tensor:
        if torch.jit.is_tracing():
            image = _check_cascade_inputs(image, points, valid, K, T_init, *self.image_size)
        else:
            _assert_dtype(points, torch.float32)
            _assert_dtype(valid, torch.bool)  # an int mask failed deep inside, naming no input
        points, K = self.network_inputs(points, K)
        T = T_init.double()
        estimates = [T]
        # Cascade.run refuses a NaN or non-rigid T_init; a program cannot raise on values, so its estimates are NaN
        T = torch.where(_rigid(T)[:, None, None], T, math.nan)
        for k in range(len(self.stages)):
            T = self.step(k, image, points, valid, K, T)
            estimates.append(T)
        return torch.stack(estimates)

    def network_inputs(self, points: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
        """The points' x, y, z and K at network size, as every stage takes them."""
        # the reflectance does not enter the depth image; index_select, as a slice would make torch.export fix
        # the column count
        return points.index_select(2, self.xyz), self.k_scale @ K.double() + self.k_shift

    def step(self, k: int, image: Tensor, points: Tensor, valid: Tensor, K: Tensor, T: Tensor) -> Tensor:
        """Stage ``k`` (from 0) from the estimate T (B×4×4 float64), on :meth:`network_inputs` → the next one."""
        sparse = project_inverse_depth_torch(points, valid, K, T, self.image_size, self.min_depths[k], self.grid)
        kernel = self.kernels[k]
        depth = F.max_pool2d(sparse.unsqueeze(1), kernel, stride=1, padding=kernel // 2)
        _, phi = self.stages[k](image, depth)
        return T @ se3_inverse(phi)  # paper Sec. III-C: Ĥ = H_init · φ̂⁻¹, iterated


# ------------------------------------------------------------------------------------- example inputs


def expert_inputs(
    size: tuple[int, int], batch: int = 2, seed: int = 0, device: str | torch.device = "cpu"
) -> tuple[Tensor, Tensor]:
    """Random image and sparse inverse-depth inputs of an expert (for tracing and checks)."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(batch, 3, *size, generator=g)
    depth = torch.rand(batch, 1, *size, generator=g) * 0.5
    depth = depth * (torch.rand(batch, 1, *size, generator=g) < 0.2)
    return image.to(device), depth.to(device)


def cascade_inputs(
    program: CascadeProgram,
    batch: int = 2,
    points: int = 4096,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> tuple[Tensor, ...]:
    """Random inputs of a cascade: points in the view of a generic camera (T_init = identity)."""
    g = torch.Generator().manual_seed(seed)
    H, W = program.crop
    focal = 0.8 * W
    K = torch.tensor([[focal, 0, (W - 1) / 2], [0, focal, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    z = 2 + 38 * torch.rand(batch, points, generator=g)
    u, v = W * torch.rand(batch, points, generator=g), H * torch.rand(batch, points, generator=g)
    xyz = torch.stack([(u - K[0, 2]) * z / focal, (v - K[1, 2]) * z / focal, z], dim=-1)
    pts = torch.cat([xyz, torch.rand(batch, points, 1, generator=g)], dim=-1).float()
    valid = torch.ones(batch, points, dtype=torch.bool)
    valid[1:, points // 2 :] = False  # exercise the padding
    image, _ = expert_inputs(program.image_size, batch, seed)
    T = torch.eye(4, dtype=torch.float64).expand(batch, 4, 4).clone()
    return tuple(t.to(device) for t in (image, pts, valid, K.expand(batch, 3, 3).clone(), T))


# ------------------------------------------------------------------------------------------- writing


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


def _check_onnx() -> None:
    missing = [m for m in ("onnx", "onnxscript") if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(
            f"--format onnx needs {' and '.join(missing)} (torch's ONNX exporter uses both): "
            f"pip install -e '.[onnx]' in the regnet-pl checkout"
        )


def _dynamic(names: Sequence[str], per_point: Sequence[str]) -> dict[str, Any]:
    """Dynamic batch for every input; also a dynamic number of points for ``per_point``, and of columns
    (3 or 4) for ``points``."""
    batch = torch.export.Dim("batch", min=1, max=4096)
    n = torch.export.Dim("points", min=1, max=2**24)
    columns = torch.export.Dim("columns", min=3, max=4)
    dims = {name: {0: batch, 1: n} if name in per_point else {0: batch} for name in names}
    if "points" in dims:
        dims["points"][2] = columns
    return dims


@contextlib.contextmanager
def _quiet_exporters() -> Iterator[None]:
    """Hide what the exporters print about themselves, not about the program: the tracer's note on shape
    checks (constant for a trace; the check on another batch size would catch a wrong one), torch's own
    LeafSpec deprecation, the ONNX exporter's list of torchvision ops it skips and its note on axis names."""
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", message=LEAFSPEC_WARNING, category=FutureWarning)
            warnings.filterwarnings("ignore", message=r"# The axis name: .* will not be used", category=UserWarning)
            yield
    finally:
        registration.setLevel(level)


def _check_space(module: nn.Module, path: Path) -> None:
    """Refuse a folder without room for the program: torch.jit.save and torch.export.save abort the process
    (SIGABRT, a C++ frame dump) on a full disk, which leaves the temporary file behind."""
    weights = sum(t.numel() * t.element_size() for t in module.state_dict().values())
    need = 2 * weights + (1 << 20)  # the weights, the graph, and a margin
    free = shutil.disk_usage(path.parent).free
    if free < need:
        raise ValueError(f"{path.parent}: {byte_size(free)} free, too little for {path.name} "
                         f"(about {byte_size(need)}); free some space or choose another --out")


def save_program(
    module: nn.Module,
    inputs: tuple[Tensor, ...],
    names: Sequence[str],
    outputs: Sequence[str],
    fmt: str,
    path: Path,
    per_point: Sequence[str] = (),
    check: Callable[[Path], float] | None = None,
) -> float:
    """Write ``module`` traced/exported on ``inputs`` as ``fmt`` to ``path`` (atomically).

    ``check`` runs on the written file before it takes the name ``path``, so a failed check leaves an earlier
    program there and its ``.json`` as they were; → what ``check`` returned, NaN without one."""
    tmp = _tmp_name(path)
    _check_space(module, path)
    verified = float("nan")
    try:
        with torch.no_grad(), _quiet_exporters():
            if fmt == "torchscript":
                torch.jit.save(torch.jit.trace(module, inputs, check_trace=False), str(tmp))
            else:
                dynamic = _dynamic(names, per_point)
                if fmt == "export":
                    torch.export.save(torch.export.export(module, inputs, dynamic_shapes=dynamic), str(tmp))
                else:
                    program = torch.onnx.export(
                        module,
                        inputs,
                        dynamo=True,
                        dynamic_shapes=dynamic,
                        input_names=list(names),
                        output_names=list(outputs),
                        opset_version=ONNX_OPSET,
                        verbose=False,
                    )
                    program.save(str(tmp))
        if check is not None:
            verified = check(tmp)
        path.with_name(path.name + ".json").unlink(missing_ok=True)  # it describes the program replaced now
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return verified


def load_program(path: Path | str, fmt: str, device: str | torch.device = "cpu") -> Any:
    """A callable for a program written by :func:`save_program` (ONNX: an onnxruntime session wrapper)."""
    path = str(path)
    if fmt == "torchscript":
        return torch.jit.load(path, map_location=device)
    if fmt == "export":
        return torch.export.load(path).module()
    import onnxruntime

    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])

    def run(*inputs: Tensor) -> tuple[Tensor, ...]:
        feed = {i.name: t.detach().cpu().numpy() for i, t in zip(session.get_inputs(), inputs, strict=True)}
        return tuple(torch.from_numpy(o) for o in session.run(None, feed))

    return run


def _max_diff(a: Tensor | Sequence[Tensor], b: Tensor | Sequence[Tensor]) -> float:
    """The largest absolute difference of the tensors ``a`` and ``b``; NaN if any is (Python's max drops a NaN
    after a number, and a program that outputs NaN passed its check)."""
    a = a if isinstance(a, tuple | list) else (a,)
    b = b if isinstance(b, tuple | list) else (b,)
    diffs = [float((x.detach().cpu().double() - y.detach().cpu().double()).abs().max())
             for x, y in zip(a, b, strict=True)]
    return _nan_max(diffs)


def _nan_max(values: Sequence[float]) -> float:
    return math.nan if any(math.isnan(v) for v in values) else max(values)


def _stage_diff(program: CascadeProgram, inputs: tuple[Tensor, ...], T: Tensor) -> float:
    """Largest difference between each stage of ``program`` and the stages ``T`` ((S+1)×B×4×4) of a written
    cascade, each stage started from the written program's own estimate before it.

    End to end the chained stages are not comparable to 1e-4: a float32 convolution that rounds otherwise
    (onnxruntime's) moves T by ~1e-6, which moves a few points across a pixel boundary at the next stage,
    and the estimates part by ~5e-4 after five stages (as a batch of frames against one at a time does)."""
    image, points, valid, K, T_init = inputs
    points, K = program.network_inputs(points, K)
    T = T.to(T_init.device)
    diffs = [_max_diff(T[0], T_init.double())]
    for k in range(len(program.stages)):
        diffs.append(_max_diff(program.step(k, image, points, valid, K, T[k]), T[k + 1]))
    return _nan_max(diffs)


def _verify(
    module: nn.Module, path: Path, written: Path, fmt: str, inputs: tuple[Tensor, ...], device: torch.device,
    end_to_end: dict[str, float] | None = None,
) -> float:
    """Largest difference between ``module`` and the file ``written`` (for ``path``) loaded back on
    ``inputs`` (another batch size than the traced one): of the outputs for an expert, of each stage for a
    cascade (:func:`_stage_diff`; ``end_to_end`` gets the difference of the final estimates)."""
    if fmt == "onnx" and importlib.util.find_spec("onnxruntime") is None:
        return float("nan")  # nothing to run an ONNX file with here; onnx.checker ran in the exporter
    loaded = load_program(written, fmt, device)
    with torch.no_grad():
        theirs = loaded(*inputs)
        if isinstance(module, CascadeProgram):
            T = theirs[0] if isinstance(theirs, tuple | list) else theirs
            diff = _stage_diff(module, inputs, T)
            if end_to_end is not None:
                end_to_end["max_abs_diff"] = _max_diff(module(*inputs), T)
        else:
            diff = _max_diff(module(*inputs), theirs)
    if not diff <= VERIFY_ATOL:
        raise ExportCheckError(
            f"{path}: the exported program differs from the model by {diff:.3g} "
            f"(> {VERIFY_ATOL}) on the check inputs; not written"
        )
    return diff


def _expert_meta(expert: Expert, program: ExpertProgram) -> dict[str, Any]:
    p = expert.preprocessing
    h, w = program.input_size
    return {
        "name": expert.name,
        "source": expert.source,
        "representation": program.representation,
        "max_rotation_deg": program.max_rotation_deg,
        "max_translation_m": program.max_translation_m,
        "f": program.f,
        "input_size": [h, w],
        "preprocessing": {
            "crop": list(p.crop) if p.crop else None,
            "scale": p.scale,
            "densify_kernel": p.densify_kernel,
            "min_depth": p.min_depth,
            "image": f"the undistorted (pinhole) image, {CROP_WINDOW if p.crop else 'uncropped'}, resized by "
            "scale with cv2.resize INTER_AREA, RGB, /255",
            "depth": "inverse depth 1/m of the LiDAR points projected at network size with K scaled per axis "
            "by the network size over the crop size, sx = w/W and sy = h/H (pixel centres at integer "
            "coordinates: c' = (c + 0.5)·s - 0.5), nearest point per pixel, points nearer than "
            "min_depth dropped, then a densify_kernel×densify_kernel max pool (stride 1)",
        },
        "normalisation": {
            "rgb_mean": program.rgb_mean.flatten().tolist(),
            "depth_mean": program.depth_mean.flatten().tolist(),
            "applied": "inside the program (subtracted from image and depth): do not subtract",
        },
        "inputs": [
            {"name": "image", "shape": ["B", 3, h, w], "dtype": "float32", "unit": "RGB in [0, 1]"},
            {
                "name": "depth",
                "shape": ["B", 1, h, w],
                "dtype": "float32",
                "unit": "inverse depth 1/m, 0 = no point",
            },
        ],
        "outputs": [
            {
                "name": "output",
                "shape": ["B", program.network.fc2.out_features],
                "dtype": "float32",
                "meaning": f"raw {program.representation} representation",
            },
            {
                "name": "phi",
                "shape": ["B", 4, 4],
                "dtype": "float64",
                "meaning": "decalibration φ̂ (LiDAR frame); corrected T_cam_velo = T_init · inverse(φ̂); "
                "NaN for a frame whose depth is all zero (no point in view)",
            },
        ],
    }


def _write_meta(path: Path, fmt: str, kind: str, body: dict[str, Any], verified: float, device: torch.device) -> Path:
    meta = {
        "format": FORMAT_VERSION,
        "kind": kind,
        "program": fmt,
        "file": path.name,
        "load": LOADERS[fmt],
        "sha256": sha256_file(path),
        "torch_version": torch.__version__,
        "device": str(device),  # tracing records where tensors are created: the inputs must be there
        "verified_max_abs_diff": None if math.isnan(verified) else verified,
        **body,
        "provenance": provenance(),  # what exported it, as every result file records
    }
    return atomic_write_text(
        path.with_name(path.name + ".json"), json.dumps(meta, indent=2, ensure_ascii=False) + "\n"
    )


def export_expert(expert: Expert, out: Path, name: str, fmt: str, device: str | torch.device = "cpu") -> Path:
    """Write one expert as ``out/<name>.<ext>`` with its ``.json`` metadata; → the program's path."""
    device = torch.device(device)
    program = ExpertProgram(expert.model).to(device)
    path = Path(out) / f"{name}{FORMATS[fmt]}"
    path.parent.mkdir(parents=True, exist_ok=True)
    check_inputs = expert_inputs(program.input_size, 3, seed=1, device=device)
    verified = save_program(
        program,
        expert_inputs(program.input_size, 2, device=device),
        ("image", "depth"),
        ("output", "phi"),
        fmt,
        path,
        check=lambda tmp: _verify(program, path, tmp, fmt, check_inputs, device),
    )
    _write_meta(path, fmt, "expert", _expert_meta(expert, program), verified, device)
    return path


def export_cascade(
    cascade: Cascade, out: Path, fmt: str, device: str | torch.device = "cpu", name: str = "cascade"
) -> Path:
    """Write the whole cascade (:class:`CascadeProgram`) as ``out/<name>.<ext>`` with its ``.json``."""
    device = torch.device(device)
    program = CascadeProgram(cascade).to(device)
    path = Path(out) / f"{name}{FORMATS[fmt]}"
    path.parent.mkdir(parents=True, exist_ok=True)
    names = ("image", "points", "valid", "K", "T_init")
    check_inputs = cascade_inputs(program, 3, 3000, seed=1, device=device)
    end_to_end: dict[str, float] = {}
    verified = save_program(
        program,
        cascade_inputs(program, 2, device=device),
        names,
        ("T",),
        fmt,
        path,
        per_point=("points", "valid"),
        check=lambda tmp: _verify(program, path, tmp, fmt, check_inputs, device, end_to_end),
    )
    h, w = program.image_size
    body = {
        "verified": "each stage from the program's own estimate before it (verified_max_abs_diff); "
        "end to end, the final estimates differ by verified_end_to_end_max_abs_diff",
        "verified_end_to_end_max_abs_diff": end_to_end.get("max_abs_diff"),  # finite: the stages passed
        "name": cascade.name,
        "source": cascade.source,
        "crop": list(program.crop),
        "scale": program.scale,
        "input_size": [h, w],
        "stages": [
            {**_expert_meta(e, s), "stage": k + 1}
            for k, (e, s) in enumerate(zip(cascade.experts, program.stages, strict=True))
        ],
        "inputs": [
            {
                "name": "image",
                "shape": ["B", 3, h, w],
                "dtype": "float32",
                "unit": f"RGB in [0, 1]: the undistorted (pinhole) image, {CROP_WINDOW}, resized by scale with "
                "cv2.resize INTER_AREA",
            },
            {
                "name": "points",
                "shape": ["B", "N", "3 or 4"],
                "dtype": "float32",
                "unit": "LiDAR frame, metres (x, y, z[, reflectance]), zero-padded",
            },
            {"name": "valid", "shape": ["B", "N"], "dtype": "bool", "unit": "False = padding"},
            {"name": "K", "shape": ["B", 3, 3], "dtype": "float64",
             "unit": f"intrinsics of the crop, pixels: {K_OF_CROP}"},
            {
                "name": "T_init",
                "shape": ["B", 4, 4],
                "dtype": "float64",
                "unit": "initial T_cam_velo, LiDAR -> camera, metres",
            },
        ],
        "outputs": [
            {
                "name": "T",
                "shape": ["S+1", "B", 4, 4],
                "dtype": "float64",
                "meaning": "T_cam_velo estimates: T[0] = T_init, T[k] after stage k; NaN for a frame whose T_init "
                "is NaN or not rigid, and from the first stage that sees no point of it",
            }
        ],
    }
    _write_meta(path, fmt, "cascade", body, verified, device)
    return path


# --------------------------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} export",
        description="Export trained experts (or a whole cascade with its re-projection) as TorchScript, "
        "torch.export or ONNX programs that need nothing but torch (ONNX: an ONNX runtime).",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--cascade", type=Path, help="cascade file: export each of its experts")
    src.add_argument("--checkpoint", type=Path, nargs="+", help="expert checkpoint(s) (.ckpt)")
    p.add_argument(
        "--format",
        nargs="+",
        action="extend",  # --format export --format onnx: both (the last alone was written)
        choices=tuple(FORMATS),
        help="export (torch.export, .pt2; the default), onnx (needs the onnx extra), torchscript (.pt, "
        "torch.jit.trace: deprecated by torch, kept for libtorch C++ programs); several may be given",
    )
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument(
        "--whole-cascade",
        action="store_true",
        help="also export the whole cascade with its re-projection (needs --cascade)",
    )
    p.add_argument("--device", default="cpu", help="device the programs will run on (default cpu)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``regnet export``; bad input raises ValueError (``regnet`` prints it as one line, exit 2)."""
    args = _parser().parse_args(argv)
    args.format = list(dict.fromkeys(args.format or ["export"]))
    check_output_path(args.out, "--out", folder=True)
    device = resolve_device(args.device)
    if "onnx" in args.format:
        _check_onnx()
    if args.whole_cascade and args.cascade is None:
        raise ValueError("--whole-cascade needs --cascade")
    if args.cascade is not None:
        cascade = Cascade.from_yaml(args.cascade, device=device)
        named = [(f"stage{k + 1}_{e.name}", e) for k, e in enumerate(cascade.experts)]
    else:
        experts = [Expert.from_checkpoint(c) for c in args.checkpoint]
        cascade = None
        names = [e.name for e in experts]
        named = [
            (n if names.count(n) == 1 else f"{n}_{k + 1}", e)
            for k, (n, e) in enumerate(zip(names, experts, strict=True))
        ]
    if cascade is not None and args.whole_cascade:
        CascadeProgram(cascade)  # refuse before writing anything
    if "torchscript" in args.format:
        # torch warns with a DeprecationWarning, which Python hides from a command's user
        print("note: torch deprecates TorchScript (torch.jit) in favour of torch.export (--format export); "
              "a .pt file serves libtorch (C++) programs for as long as torch keeps it", file=sys.stderr)
    # systemctl stop, docker stop, timeout: the program being written goes with its temporary file too
    try:
        with terminated_as_exit():
            for fmt in args.format:
                for name, expert in named:
                    print(f"wrote {export_expert(expert, args.out, name, fmt, device)}")
                if cascade is not None and args.whole_cascade:
                    print(f"wrote {export_cascade(cascade, args.out, fmt, device)}")
    except ExportCheckError as err:  # not the user's input: exit 1, but one line
        say_error("export", err)
        return 1
    return 0
