"""LiDAR points → camera pixels → z-buffered inverse-depth image, and the paper's max-pool densification.

Frames and units: ``points`` are in the LiDAR (velodyne) frame, metres; ``T_cam_velo`` (4×4) maps them
into the camera frame; ``K`` (3×3) is the pinhole intrinsic matrix, pixels; image sizes are
``(height, width)``. The camera looks along +z: depth is camera z in metres, inverse depth 1/z in 1/m.

Pixel convention: pixel centres sit at integer coordinates, so pixel ``(row, col)`` covers
``u ∈ [col - 0.5, col + 0.5)``, ``v ∈ [row - 0.5, row + 0.5)``, and a point at ``(u, v)`` goes to the
pixel whose centre is nearest: ``col = floor(u + 0.5)``, ``row = floor(v + 0.5)`` (u = 9.49 → 9,
u = 9.5 → 10). This is the convention of K from a standard calibration (KITTI's P_rect included).

The inverse-depth image is a true z-buffer: a pixel hit by several points keeps the nearest one (the
largest inverse depth) whatever their order, through one ``scatter_reduce_(reduce="amax")``. Points
behind the camera, closer than ``min_depth`` or not finite are dropped. Inputs are torch tensors (CPU
or GPU, float32 or float64: the dtype and device of ``points`` are the result's) or NumPy arrays.

How it is fast. The passes over all N points dominate, so there are few of them: one matrix product
for three affine rows, a fused depth + field-of-view test that is loose by one pixel (no division; it
works in place), one compaction, then the exact rounding and bounds test on the ~15 % of a KITTI scan
that survive. On CPU every pass runs in NumPy on the same memory (torch's CPU comparisons and small ops
cost 2-6× more, and its bmm of a 3×4 by the 4×N scan 2× more than NumPy's BLAS, held to one thread);
every other device runs the same steps in torch. Both paths give the same images up to float32
rounding (tests/test_projection.py runs each against a brute-force reference). The stages are the
private functions below, which ``bench/bench_projection.py`` times one by one.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from threadpoolctl import ThreadpoolController
from torch import Tensor

__all__ = ["MIN_POINTS_IN_VIEW", "camera_matrix", "densify", "points_in_view", "project_inverse_depth",
           "project_points"]

# Fewer LiDAR points than this in the image leave a network nothing to match (regnet calibrate and monitor
# leave such frames out; regnet check says so): a KITTI frame has ~15k, a T_cam_velo in mm or cm ~100.
MIN_POINTS_IN_VIEW = 500

ArrayLike = Tensor | np.ndarray


def _as_tensor(x: ArrayLike, name: str) -> Tensor:
    if isinstance(x, np.ndarray):
        # torch refuses negative strides (points[::-1]) with an error that names no argument: copy those
        return torch.from_numpy(x if min(x.strides, default=0) >= 0 else np.ascontiguousarray(x))
    if not isinstance(x, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
    return x


def _check_points(points: Tensor) -> None:
    if points.ndim < 2 or points.shape[-1] not in (3, 4):
        raise ValueError(f"points: expected shape (..., N, 3) or (..., N, 4), got {tuple(points.shape)}")
    if points.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"points: expected float32 or float64, got {points.dtype}")


def camera_matrix(K: ArrayLike, T_cam_velo: ArrayLike, dtype: torch.dtype = torch.float64,
                  device: torch.device | str | None = None) -> Tensor:
    """The ...×3×4 projection ``K · T_cam_velo[:3]`` (LiDAR metres → homogeneous pixels).

    K: ...×3×3 (pixels), T_cam_velo: ...×4×4 (LiDAR → camera, metres). The product is formed in
    float64 whatever ``dtype`` is, so a float32 projection loses no accuracy to it.
    """
    K = _as_tensor(K, "K")
    T = _as_tensor(T_cam_velo, "T_cam_velo")
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected shape (..., 3, 3), got {tuple(K.shape)}")
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T_cam_velo: expected shape (..., 4, 4), got {tuple(T.shape)}")
    device = K.device if device is None else device
    M = K.to(device, torch.float64) @ T.to(device, torch.float64)[..., :3, :]
    return M.to(dtype)


def project_points(points: ArrayLike, K: ArrayLike, T_cam_velo: ArrayLike) -> tuple[Tensor, Tensor]:
    """Pinhole projection of LiDAR points, without rounding or culling.

    points: ...×N×3 or ...×N×4 (x, y, z[, reflectance — ignored]) in the LiDAR frame, metres.
    K: ...×3×3, T_cam_velo: ...×4×4, broadcast against the leading dimensions of ``points``.
    Returns ``uv`` ...×N×2 (pixels, centres at integer coordinates) and ``z`` ...×N (camera depth,
    metres), in the dtype and on the device of ``points``. ``uv`` is meaningless where ``z <= 0``.
    """
    points = _as_tensor(points, "points")
    _check_points(points)
    M = camera_matrix(K, T_cam_velo, points.dtype, points.device)
    xyz = points[..., :3] @ M[..., :3].mT + M[..., None, :, 3]
    z = xyz[..., 2]
    return xyz[..., :2] / z[..., None], z


def points_in_view(points: ArrayLike, K: ArrayLike, T_cam_velo: ArrayLike, image_size: Sequence[int],
                   min_depth: float) -> int:
    """How many points (N×3 / N×4, one scan) land in the image (height, width) under ``T_cam_velo``, ``min_depth``
    m or further: those :func:`project_inverse_depth` draws before the z-buffer."""
    if len(getattr(points, "shape", ())) != 2:
        raise ValueError(f"points: expected one scan N×3 or N×4, got shape {tuple(getattr(points, 'shape', ()))}")
    uv, z = project_points(points, K, T_cam_velo)
    col, row = torch.floor(uv[:, 0] + 0.5), torch.floor(uv[:, 1] + 0.5)  # the pixel convention above
    H, W = image_size
    # a NaN reflectance drops the point from the image, so it must not count here either
    finite = _as_tensor(points, "points").isfinite().all(-1).to(z.device)
    ok = (z >= min_depth) & (col >= 0) & (col < W) & (row >= 0) & (row < H) & finite
    return int(ok.sum())


# ---------------------------------------------------------------------------------- projection stages

# On CPU the element-wise passes run in NumPy on the very same buffers (see _indices_numpy); False
# forces the device-generic torch path everywhere (the tests use it to check both paths agree).
_CPU_FAST_PATH = True


def _numpy64(x: ArrayLike, name: str, shape: tuple[int, int]) -> np.ndarray:
    x = x.detach().cpu().numpy() if isinstance(x, Tensor) else x
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
    if x.ndim not in (2, 3) or x.shape[-2:] != shape:
        raise ValueError(f"{name}: expected shape {shape} or (B, *{shape}), got {x.shape}")
    return x.astype(np.float64, copy=False)


def _weights(K: ArrayLike, T_cam_velo: ArrayLike, image_size: tuple[int, int], channels: int) -> np.ndarray:
    """B'×5×(C+1) float64 affine maps of the two passes (B' = 1 when one K and one T serve the batch).

    Rows 0-2, ``(X', Y', Z)``, serve the loose field-of-view test on all points: a point can land in the
    image only if ``max(|X'|, |Y'|) <= Z``, where ``X' = (X - c_u Z) / h_u`` with ``(X, Y, Z) = K T x``,
    the image centre ``c_u = (W - 1) / 2`` and ``h_u = W / 2 + 1``, one pixel more than the half-width:
    the test needs no division, and its rounding cannot drop a point that the exact test keeps. Row 2
    is the depth itself, so the depth test on it is exact.
    Rows 3-4, ``(X + Z/2, Y + Z/2)``, give a candidate's pixel: ``col = floor((X + Z/2) / Z) =
    floor(u + 0.5)``. Column 3 is zero for C = 4 (the reflectance); the last column is the translation.
    Tiny matrices: NumPy on the host is ~10× cheaper than a dozen torch dispatches.
    """
    K, T = _numpy64(K, "K", (3, 3)), _numpy64(T_cam_velo, "T_cam_velo", (4, 4))
    if K.ndim == 3 and T.ndim == 3 and len(K) != len(T):
        raise ValueError(f"K / T_cam_velo: batches of {len(K)} and {len(T)}; give one of each or as many of both")
    M = (K @ T[..., :3, :]).reshape(-1, 3, 4)
    H, W = image_size
    cu, cv, hu, hv = (W - 1) / 2, (H - 1) / 2, W / 2 + 1, H / 2 + 1
    G = np.array([[1 / hu, 0, -cu / hu], [0, 1 / hv, -cv / hv], [0, 0, 1], [1, 0, 0.5], [0, 1, 0.5]])
    A = np.zeros((M.shape[0], 5, channels + 1))
    A[..., :3] = G @ M[..., :3]
    A[..., channels] = M[..., 3] @ G.T
    return A


def _transform(points: Tensor, A: Tensor) -> Tensor:
    """B×R×N = A[:, :, :C] · pointsᵀ + A[:, :, C] for B×N×C points and 1×R×(C+1) or B×R×(C+1) maps.

    The row-major result keeps the element-wise passes that follow contiguous.
    """
    B, _, C = points.shape
    A = A.expand(B, *A.shape[1:])
    return torch.bmm(A[:, :, :C], points.mT).add_(A[:, :, C:])


def _candidate_xy(points: Tensor, A: Tensor, idx: Tensor) -> Tensor:
    """2×k pixel rows ``(X + Z/2, Y + Z/2)`` of the points ``idx`` (flat into B·N)."""
    B, N, C = points.shape
    sel = points.reshape(B * N, C).index_select(0, idx)
    if A.shape[0] == 1:
        return torch.mm(A[0, 3:, :C], sel.T).add_(A[0, 3:, C:])
    Ak = A[:, 3:].index_select(0, idx // N)
    return torch.baddbmm(Ak[:, :, C:], Ak[:, :, :C], sel[:, :, None]).squeeze(2).T


_BLAS: ThreadpoolController | None = None


def _one_blas_thread():  # noqa: ANN202 - threadpoolctl's context manager
    """NumPy's BLAS held to one thread: a 3×4 by 4×N product is memory-bound, and a multi-threaded one
    ran 2× slower on a loaded 2-core machine and would oversubscribe DataLoader workers."""
    global _BLAS
    if _BLAS is None:
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


def _transform_numpy(points: np.ndarray, A: np.ndarray) -> np.ndarray:
    """:func:`_transform` in NumPy: B×R×N rows for B×N×C points (a strided view is fine) and 1×R×(C+1) or
    B×R×(C+1) maps of the points' dtype."""
    C = points.shape[2]
    # non-finite points give NaN rows, which the loose test drops: nothing to warn about
    with _one_blas_thread(), np.errstate(invalid="ignore"):
        rows = np.matmul(A[:, :, :C], points.transpose(0, 2, 1))
    rows += A[:, :, C:]
    return rows


def _frame_bounds(idx: np.ndarray, B: int, N: int) -> np.ndarray:
    """Where each frame's candidates start in the sorted flat indices ``idx`` (into B·N), and the end: B+1."""
    return np.array([0, len(idx)]) if B == 1 else np.searchsorted(idx, np.arange(B + 1) * N)


def _candidate_xy_numpy(points: np.ndarray, A: np.ndarray, idx: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """:func:`_candidate_xy` in NumPy; ``bounds``: :func:`_frame_bounds`. Each frame's candidates are one
    slice and get one small matrix product with that frame's map (5× faster than an einsum over a
    per-candidate gather of the maps)."""
    B, N, C = points.shape
    sel = np.take(points.reshape(B * N, C), idx, axis=0)
    xy = np.empty((2, len(idx)), points.dtype)
    # an infinite point can pass the loose test (inf <= inf): its NaN pixel fails the exact one, silently
    with np.errstate(invalid="ignore"):
        for b, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
            Ab = A[b if A.shape[0] > 1 else 0]
            np.matmul(Ab[3:, :C], sel[lo:hi].T, out=xy[:, lo:hi])
            xy[:, lo:hi] += Ab[3:, C:]
    return xy


def _loose_test_numpy(rows: np.ndarray, min_depth: float, valid: np.ndarray | None) -> np.ndarray:
    """B×N mask of the points in front of min_depth that pass the loose FoV test (rows: B×3×N X', Y',
    Z; rows 0-1 are overwritten)."""
    a = np.abs(rows[:, :2], out=rows[:, :2])  # in place: no new N-sized buffers
    bound = np.maximum(np.maximum(a[:, 0], a[:, 1], out=a[:, 0]), min_depth, out=a[:, 0])
    keep = rows[:, 2] >= bound  # NaN anywhere fails
    return keep if valid is None else keep & valid


def _pixel_index_numpy(xy: np.ndarray, Z: np.ndarray, bounds: np.ndarray,
                       image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Exact pixel and bounds test of the candidates (xy: 2×k rows X + Z/2, Y + Z/2; Z: k depths;
    bounds: :func:`_frame_bounds`).

    Returns the flat index into B·H·W (int64) and the inverse depth of those inside the image.
    """
    H, W = image_size
    with np.errstate(invalid="ignore"):  # inf / inf of an infinite point: NaN, which the bounds test drops
        cr = np.floor(np.divide(xy, Z, out=xy), out=xy)  # (col, row)
    ok = (cr[0] >= 0) & (cr[0] < W) & (cr[1] >= 0) & (cr[1] < H)
    # masked before the cast: a non-finite point that passed the loose test is NaN here, and casting NaN warns
    flat = cr[1][ok].astype(np.int64) * W + cr[0][ok].astype(np.int64)
    if len(bounds) > 2:
        kept = [np.count_nonzero(ok[lo:hi]) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
        flat += np.repeat(np.arange(len(kept)) * (H * W), kept)
    return flat, 1 / Z[ok]


def _indices_numpy(points: np.ndarray, A: np.ndarray, image_size: tuple[int, int], min_depth: float,
                   valid: np.ndarray | None) -> tuple[Tensor, Tensor]:
    """CPU fast path: flat pixel indices and inverse depths of the points that land in the image.

    torch's CPU comparisons, nonzero and small element-wise ops cost 2-6× NumPy's here (bool output
    is not vectorised; ~5 µs per dispatch on 16k candidates), so every pass runs in NumPy on views of
    the same memory; only the z-buffer's scatter stays in torch.
    """
    B, N, _ = points.shape
    rows = _transform_numpy(points, A[:, :3])
    keep = _loose_test_numpy(rows, min_depth, valid)
    idx = np.flatnonzero(keep)
    bounds = _frame_bounds(idx, B, N)
    Z = np.take(rows[:, 2].reshape(-1), idx)
    xy = _candidate_xy_numpy(points, A, idx, bounds)
    flat, inv = _pixel_index_numpy(xy, Z, bounds, image_size)
    return torch.from_numpy(flat), torch.from_numpy(inv)


def _indices_torch(rows: Tensor, points: Tensor, A: Tensor, image_size: tuple[int, int],
                   min_depth: float, valid: Tensor | None) -> tuple[Tensor, Tensor]:
    """Device-generic path of :func:`_indices_numpy`; rejected candidates get index 0 and value 0, which
    the amax z-buffer ignores (it starts at 0), so no second compaction (a host sync on GPU) is needed."""
    H, W = image_size
    N = points.shape[1]
    keep = rows[:, 2] >= rows[:, :2].abs().amax(1).clamp(min=min_depth)
    if valid is not None:
        keep &= valid
    idx = keep.view(-1).nonzero().squeeze(1)
    Z = rows[:, 2].reshape(-1).index_select(0, idx)
    cr = (_candidate_xy(points, A, idx) / Z).floor()  # (col, row)
    ok = (cr[0] >= 0) & (cr[0] < W) & (cr[1] >= 0) & (cr[1] < H)
    flat = ((idx // N) * H + cr[1].long()) * W + cr[0].long()
    return torch.where(ok, flat, 0), torch.where(ok, 1 / Z, 0)


def _zbuffer(flat: Tensor, inv: Tensor, shape: tuple[int, ...]) -> Tensor:
    """Scatter inverse depths into a zero image, keeping the largest (nearest) per pixel."""
    buf = inv.new_zeros(int(np.prod(shape)))
    buf.scatter_reduce_(0, flat, inv, reduce="amax")
    return buf.view(shape)


def project_inverse_depth(points: ArrayLike, K: ArrayLike, T_cam_velo: ArrayLike,
                          image_size: Sequence[int], min_depth: float = 0.1,
                          valid: ArrayLike | None = None) -> Tensor:
    """Sparse inverse-depth image (1/m, camera frame) of a LiDAR scan; 0 where no point falls.

    points: N×3 / N×4 (x, y, z[, reflectance]) in the LiDAR frame, metres — or B×N×3 / B×N×4 with a
        B×N boolean ``valid`` mask for padded batches.
    K: 3×3 or B×3×3 (pixels); T_cam_velo: 4×4 or B×4×4 (LiDAR → camera, metres). A single K or T is
        shared by the whole batch.
    image_size: (height, width) in pixels. min_depth: points with camera depth below it (metres) are
        dropped, as are points behind the camera and non-finite ones (NaN or inf in any column: a NaN
        reflectance too, which the loaders set to 0; pass ``points[..., :3]`` to keep such points).
    Returns H×W (B×H×W when batched) in the dtype and on the device of ``points``. Each pixel holds the
    inverse depth of the nearest point whose projection rounds to it (see the module docstring). The
    image is not differentiable with respect to the inputs.
    """
    points = _as_tensor(points, "points").detach()
    _check_points(points)
    if points.ndim not in (2, 3):
        raise ValueError(f"points: expected shape (N, C) or (B, N, C), got {tuple(points.shape)}")
    if len(image_size) != 2 or any(int(s) != s or s < 1 for s in image_size):
        raise ValueError(f"image_size: expected (height, width) positive integers, got {tuple(image_size)}")
    if not min_depth > 0:
        raise ValueError(f"min_depth: expected a positive depth in metres, got {min_depth}")
    size = (int(image_size[0]), int(image_size[1]))
    batched = points.ndim == 3
    pts = points if batched else points[None]
    B, N, C = pts.shape
    A = _weights(K, T_cam_velo, size, C)
    if A.shape[0] not in (1, B) or (not batched and A.shape[0] != 1):
        raise ValueError(f"K / T_cam_velo: batch of {A.shape[0]} does not match points {tuple(points.shape)}")
    if valid is not None:
        valid = _as_tensor(valid, "valid").to(pts.device)
        if valid.dtype != torch.bool or valid.shape != points.shape[:-1]:
            raise ValueError(f"valid: expected a bool mask of shape {tuple(points.shape[:-1])}, "
                             f"got {valid.dtype} {tuple(valid.shape)}")
        valid = valid.view(B, N)
    if _CPU_FAST_PATH and pts.device.type == "cpu":
        p = pts.numpy()
        flat, inv = _indices_numpy(p, A.astype(p.dtype), size, min_depth, None if valid is None else valid.numpy())
    else:
        A_t = torch.from_numpy(A).to(pts.device, pts.dtype)
        flat, inv = _indices_torch(_transform(pts, A_t[:, :3]), pts, A_t, size, min_depth, valid)
    out = _zbuffer(flat, inv, (B, *size))
    return out if batched else out[0]


# ---------------------------------------------------------------------------------------- densify


def _kernel_size(kernel: int | Sequence[int]) -> tuple[int, int]:
    kh, kw = (kernel, kernel) if isinstance(kernel, numbers.Integral) else tuple(kernel)
    if not all(isinstance(k, numbers.Integral) and not isinstance(k, bool) and k >= 1 and k % 2 == 1
               for k in (kh, kw)):
        raise ValueError(f"kernel: expected an odd positive int or (height, width) pair, got {kernel!r}")
    return int(kh), int(kw)


def densify(depth: Tensor, kernel: int | Sequence[int] = 5, out: Tensor | None = None) -> Tensor:
    """The paper's max-pool upsampling of a sparse inverse-depth image: stride 1, same size.

    depth: H×W, B×H×W or B×1×H×W inverse depth (1/m, 0 = no point), as :func:`project_inverse_depth`
    returns it. kernel: odd window size in pixels, an int or (height, width). A pixel takes the largest
    inverse depth — the nearest point — within the window, so occlusion order is kept. The default 5
    closes the gaps between the rings of a 64-beam LiDAR (≈0.4°, ≈5 px at KITTI's f ≈ 721 px).
    out: optional contiguous tensor like ``depth`` for the result; it may be ``depth`` itself, which
    saves an image-sized allocation when the sparse image is not needed any more.

    Equals ``max_pool2d(depth, kernel, stride=1, padding=kernel // 2)`` on every device, NaN included (it spreads
    over its window, as a NaN depth gives a NaN estimate rather than a wrong one). On CPU it runs
    as OpenCV's separable dilation, ~40× faster there than torch's single-channel max_pool2d (0.24 ms
    against 11 ms for 1242×375 float32 on one core).
    """
    if not isinstance(depth, Tensor):
        raise TypeError(f"depth: expected a torch.Tensor, got {type(depth).__name__}")
    if depth.ndim not in (2, 3, 4) or (depth.ndim == 4 and depth.shape[1] != 1):
        raise ValueError(f"depth: expected shape (H, W), (B, H, W) or (B, 1, H, W), got {tuple(depth.shape)}")
    if depth.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"depth: expected float32 or float64, got {depth.dtype}")
    if out is not None and (out.shape != depth.shape or out.dtype != depth.dtype
                            or out.device != depth.device or not out.is_contiguous()):
        raise ValueError(f"out: expected a contiguous {depth.dtype} tensor of shape {tuple(depth.shape)} on "
                         f"{depth.device}, got {out.dtype} {tuple(out.shape)} on {out.device}")
    kh, kw = _kernel_size(kernel)
    H, W = depth.shape[-2:]
    # cv2.dilate drops a NaN or moves it off its window (a user's depth map with holes as NaN): such an image
    # takes max_pool2d, which spreads it over its window as on the GPU. NumPy's max finds one in ~5 % of a dilation
    if depth.device.type != "cpu" or np.isnan(depth.detach().numpy().max(initial=0)):
        pooled = F.max_pool2d(depth.reshape(-1, 1, H, W), (kh, kw), stride=1, padding=(kh // 2, kw // 2))
        return pooled.view(depth.shape) if out is None else out.copy_(pooled.view(depth.shape))
    # cv2.dilate's default border is -inf-like, i.e. max_pool2d's padding; it may work in place
    element = np.ones((kh, kw), np.uint8)
    images = depth.detach().reshape(-1, H, W).contiguous().numpy()
    result = np.empty_like(images) if out is None else out.detach().view(-1, H, W).numpy()
    for src, dst in zip(images, result, strict=True):
        cv2.dilate(src, element, dst=dst)
    return torch.from_numpy(result).view(depth.shape) if out is None else out
