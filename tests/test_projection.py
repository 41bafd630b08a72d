"""regnet_pl.projection: z-buffered inverse-depth projection and max-pool densification.

Oracles: a brute-force float64 reference (a Python loop over the points, keeping the nearest per pixel)
on the real KITTI sample and on random clouds; constructed occluders for the z-buffer semantics; torch's
max_pool2d for densify. Every projection test runs on both implementations: the CPU fast path and the
device-generic torch path (what runs on a GPU), forced onto the CPU here.
"""

from __future__ import annotations

import math
from itertools import permutations
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from regnet_pl import projection
from regnet_pl.projection import densify, points_in_view, project_inverse_depth, project_points

DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_unknown_sync"


# ------------------------------------------------------------------------------------------- oracles


def reference_inverse_depth(points: np.ndarray, K: np.ndarray, T: np.ndarray, size: tuple[int, int],
                            min_depth: float = 0.1) -> np.ndarray:
    """Brute force in float64: camera frame, then pixels, then one point at a time keeping the nearest."""
    H, W = size
    cam = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    pix = cam @ K.T
    out = np.zeros((H, W))
    for (x, y, _), z in zip(pix, cam[:, 2], strict=True):
        if not z >= min_depth:  # also drops NaN
            continue
        col, row = math.floor(x / z + 0.5), math.floor(y / z + 0.5)
        if 0 <= col < W and 0 <= row < H:
            out[row, col] = max(out[row, col], 1 / z)
    return out


def _read_calib(path: Path) -> dict[str, np.ndarray]:
    values = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        try:
            values[key] = np.array([float(v) for v in rest.split()])
        except ValueError:
            continue  # calib_time: a date
    return values


def load_kitti_sample(root: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int], list[np.ndarray],
                                          list[Path]]:
    """K, T_cam_velo, (H, W), scans and image paths of the sample, parsed independently of regnet_pl.

    T_cam_velo = [I | K⁻¹ P_rect_02[:, 3]] · R_rect_00 · [R | T], so K · T_cam_velo[:3] is the devkit's
    P_rect_02 · R_rect_00 · [R | T] (pykitti's T_cam2_velo keeps only the x part of that offset).
    """
    cam = _read_calib(root / DATE / "calib_cam_to_cam.txt")
    velo = _read_calib(root / DATE / "calib_velo_to_cam.txt")
    P = cam["P_rect_02"].reshape(3, 4)
    K = P[:, :3].copy()
    offset, rect, rt = np.eye(4), np.eye(4), np.eye(4)
    offset[:3, 3] = np.linalg.solve(K, P[:, 3])
    rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    rt[:3, :3], rt[:3, 3] = velo["R"].reshape(3, 3), velo["T"]
    T = offset @ rect @ rt
    assert np.allclose(K @ T[:3], P @ rect @ rt, atol=1e-9)
    width, height = cam["S_rect_02"]
    scans = sorted((root / DATE / DRIVE / "velodyne_points" / "data").glob("*.bin"))
    images = sorted((root / DATE / DRIVE / "image_02" / "data").glob("*.png"))
    points = [np.fromfile(p, dtype=np.float32).reshape(-1, 4) for p in scans]
    return K, T, (int(height), int(width)), points, images


@pytest.fixture(scope="module")
def kitti(kitti_sample_root: Path):
    return load_kitti_sample(kitti_sample_root)


@pytest.fixture(scope="module")
def kitti_references(kitti) -> list[np.ndarray]:
    K, T, size, scans, _ = kitti
    return [reference_inverse_depth(points, K, T, size) for points in scans]


@pytest.fixture(params=["cpu_fast_path", "generic_torch_path"])
def path(request, monkeypatch) -> str:
    monkeypatch.setattr(projection, "_CPU_FAST_PATH", request.param == "cpu_fast_path")
    return request.param


# A small camera for constructed scenes: f = 10 px, principal point at the centre of a 10×8 image.
K_SMALL = np.array([[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]])
SIZE_SMALL = (8, 10)


def at_pixel(u: float, v: float, z: float) -> list[float]:
    """A camera-frame point (T = I) that projects to (u, v) at depth z under K_SMALL."""
    return [(u - 4.5) * z / 10, (v - 3.5) * z / 10, z, 0.0]


def project_small(points: list[list[float]], dtype=torch.float64, **kw) -> torch.Tensor:
    return project_inverse_depth(torch.tensor(points, dtype=dtype), K_SMALL, np.eye(4), SIZE_SMALL, **kw)


# ------------------------------------------------------------------------------ real data vs the oracle


def test_float64_equals_brute_force_reference_on_every_real_frame(kitti, kitti_references, path):
    K, T, size, scans, _ = kitti
    for points, ref in zip(scans, kitti_references, strict=True):
        ours = project_inverse_depth(torch.from_numpy(points).double(), K, T, size).numpy()
        assert (ref > 0).sum() > 14_000  # ~16k pixels per KITTI frame
        np.testing.assert_array_equal(ours > 0, ref > 0)
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=0)


def test_float32_agrees_with_float64_up_to_boundary_rounding(kitti, path):
    # float32 puts u ≈ 1000 px at ±6e-5 px, so of ~16k points about 2 cross a pixel border: allow 0.1 %.
    K, T, size, scans, _ = kitti
    for points in scans[:3]:
        p = torch.from_numpy(points)
        d64 = project_inverse_depth(p.double(), K, T, size).numpy()
        d32 = project_inverse_depth(p, torch.tensor(K, dtype=torch.float32),
                                    torch.tensor(T, dtype=torch.float32), size)
        assert d32.dtype == torch.float32
        d32 = d32.double().numpy()
        budget = 1e-3 * (d64 > 0).sum()
        assert ((d64 > 0) != (d32 > 0)).sum() <= budget
        both = (d64 > 0) & (d32 > 0)
        assert (np.abs(d32 - d64)[both] > 1e-5 * d64[both]).sum() <= budget


def test_numpy_inputs_and_point_layouts(kitti):
    K, T, size, scans, _ = kitti
    points = scans[0]
    expected = project_inverse_depth(torch.from_numpy(points), torch.from_numpy(K), torch.from_numpy(T), size)
    assert torch.equal(project_inverse_depth(points, K, T, size), expected)
    # x, y, z only, and a strided view of the N×4 scan (what a Frame's points[:, :3] gives)
    assert torch.equal(project_inverse_depth(np.ascontiguousarray(points[:, :3]), K, T, size), expected)
    assert torch.equal(project_inverse_depth(torch.from_numpy(points)[:, :3], K, T, size), expected)


def test_batched_with_padding_equals_per_item(kitti, path):
    K, T, size, scans, _ = kitti
    shift = np.eye(4)
    shift[:3, 3] = [0.3, -0.1, 0.2]
    # a frame with no point in view between two others: its candidates are an empty slice
    nothing = np.zeros((1000, 4), np.float32)
    items = [(scans[0], T), (nothing, T), (scans[1][:90_000], T @ shift), (scans[2][:50_000], shift @ T)]
    N = max(len(p) for p, _ in items)
    for dtype in (torch.float64, torch.float32):
        # padding that would land in the image (1 m in front of the camera) must be ignored
        padded = torch.zeros(len(items), N, 4, dtype=dtype)
        padded[:, :, 0] = 1.0
        valid = torch.zeros(len(items), N, dtype=torch.bool)
        for b, (p, _) in enumerate(items):
            padded[b, : len(p)] = torch.from_numpy(p)
            valid[b, : len(p)] = True
        Ts = torch.from_numpy(np.stack([t for _, t in items]))
        batched = project_inverse_depth(padded, K, Ts, size, valid=valid)
        assert batched.shape == (4, *size) and batched.dtype == dtype and not batched[1].any()
        for b, (p, t) in enumerate(items):
            single = project_inverse_depth(torch.from_numpy(p).to(dtype), K, t, size)
            torch.testing.assert_close(batched[b], single, rtol=1e-6, atol=0)
    # one K and one T shared by the batch
    same = project_inverse_depth(torch.from_numpy(np.stack([scans[0], scans[0]])), K, T, size)
    assert torch.equal(same[0], same[1])
    assert torch.equal(same[0], project_inverse_depth(torch.from_numpy(scans[0]), K, T, size))


def test_fast_path_and_generic_path_agree_up_to_float32_rounding(kitti, monkeypatch):
    # NumPy's BLAS and torch's bmm round the float32 products differently: of ~16k pixels, 0-2 points
    # land one pixel over and a few inverse depths differ in the last bit; float64 is exact on both paths
    # (test_float64_equals_brute_force_reference_on_every_real_frame).
    K, T, size, scans, _ = kitti
    for points in scans:
        images = []
        for fast in (True, False):
            monkeypatch.setattr(projection, "_CPU_FAST_PATH", fast)
            images.append(project_inverse_depth(torch.from_numpy(points), K, T, size).double().numpy())
        fast_image, generic_image = images
        assert ((fast_image > 0) != (generic_image > 0)).sum() <= 1e-3 * (generic_image > 0).sum()
        both = (fast_image > 0) & (generic_image > 0)
        np.testing.assert_allclose(fast_image[both], generic_image[both], rtol=3e-7, atol=0)


def test_the_cpu_path_leaves_the_blas_thread_count_as_it_was(kitti):
    # the fast path holds NumPy's BLAS to one thread for its matrix product, and only for that
    from threadpoolctl import threadpool_info

    def blas_threads() -> list[int]:
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    K, T, size, scans, _ = kitti
    before = blas_threads()
    assert before
    project_inverse_depth(torch.from_numpy(scans[0]), K, T, size)
    assert blas_threads() == before


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(kitti):
    K, T, size, scans, _ = kitti
    points = torch.from_numpy(np.stack([scans[0][:100_000], scans[1][:100_000]]))
    for dtype in (torch.float32, torch.float64):
        cpu = project_inverse_depth(points.to(dtype), K, T, size)
        gpu = project_inverse_depth(points.to("cuda", dtype), torch.from_numpy(K).cuda(),
                                    torch.from_numpy(T).cuda(), size)
        assert gpu.device.type == "cuda" and gpu.dtype == dtype
        gpu = gpu.cpu()
        assert ((cpu > 0) != (gpu > 0)).sum() <= 1e-3 * (cpu > 0).sum()
        both = (cpu > 0) & (gpu > 0)
        torch.testing.assert_close(gpu[both], cpu[both], rtol=1e-5, atol=0)
        for kernel in (5, (7, 3)):  # a non-square window: max_pool2d's padding is (height, width) too
            torch.testing.assert_close(densify(gpu.cuda(), kernel).cpu(), densify(gpu, kernel))


# -------------------------------------------------------------------------------- z-buffer semantics


def test_nearest_point_wins_whatever_the_order(path):
    # regression: public reimplementations keep the last write, so the far point wins when written last
    pts = [at_pixel(5, 3, 5.0), at_pixel(5.2, 2.9, 2.0), at_pixel(4.8, 3.3, 8.0)]
    for order in permutations(pts):
        image = project_small(list(order))
        assert image[3, 5] == 0.5
        assert (image > 0).sum() == 1


def test_ties_and_independent_pixels(path):
    image = project_small([at_pixel(2, 2, 4.0), at_pixel(2.1, 1.9, 4.0), at_pixel(7, 6, 3.0)])
    assert image[2, 2] == 0.25 and image[6, 7] == 1 / 3
    assert (image > 0).sum() == 2


def test_min_depth_is_inclusive_and_a_nearer_dropped_point_does_not_occlude(path):
    image = project_small([at_pixel(5, 3, 0.05), at_pixel(5, 3, 3.0), at_pixel(2, 2, 0.5),
                           at_pixel(7, 2, 0.49)], min_depth=0.5)
    assert image[3, 5] == 1 / 3  # 0.05 m < min_depth: dropped, the point behind it shows
    assert image[2, 2] == 2.0  # exactly min_depth: kept
    assert image[2, 7] == 0  # just closer: dropped


@pytest.mark.filterwarnings("error")  # regression: NumPy warned "invalid value encountered in matmul"
def test_points_behind_the_camera_or_not_finite_are_dropped(path):
    behind = [[x * -2, y * -2, -2.0, 0] for x, y, _, _ in [at_pixel(5, 3, 1.0), at_pixel(1, 1, 1.0)]]
    bad = [[0, 0, 0, 0], [np.nan, 0, 5, 0], [0, np.inf, 5, 0], [0, 0, np.inf, 0], [np.nan] * 4]
    image = project_small(behind + bad)
    assert torch.isfinite(image).all() and (image == 0).all()
    # one good point among them still shows
    assert project_small(behind + bad + [at_pixel(1, 1, 2.0)])[1, 1] == 0.5


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_rounding_to_the_nearest_pixel_centre(path, dtype):
    # K = I, T = I: u = x / z exactly; col = floor(u + 0.5), pixel centres at integer coordinates
    size = (20, 20)

    def where(u: float, v: float) -> list[tuple[int, int]]:
        image = project_inverse_depth(torch.tensor([[u, v, 1.0, 0]], dtype=dtype), np.eye(3), np.eye(4), size)
        return [tuple(rc) for rc in image.nonzero().tolist()]

    assert where(9.49, 3.0) == [(3, 9)]
    assert where(9.5, 3.0) == [(3, 10)]
    assert where(3.0, 9.49) == [(9, 3)]
    assert where(3.0, 9.5) == [(10, 3)]
    assert where(-0.5, 0.0) == [(0, 0)]  # the first pixel covers [-0.5, 0.5)
    assert where(-0.51, 0.0) == []
    assert where(19.49, 19.49) == [(19, 19)]
    assert where(19.5, 3.0) == []  # the last pixel ends at W - 0.5
    assert where(3.0, 19.5) == []


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 300))
def test_random_clouds_equal_the_reference_and_ignore_order(seed, n):
    rng = np.random.default_rng(seed)
    # points around and behind the camera, many sharing pixels (the image is small)
    points = np.concatenate([rng.uniform(-4, 4, (n, 2)), rng.uniform(-2, 10, (n, 1)),
                             rng.uniform(0, 1, (n, 1))], axis=1)
    angle = rng.uniform(-0.3, 0.3)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
    T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    ref = reference_inverse_depth(points, K_SMALL, T, SIZE_SMALL, min_depth=0.2)
    order = rng.permutation(n)
    for fast in (True, False):
        projection._CPU_FAST_PATH = fast
        try:
            ours = project_inverse_depth(points, K_SMALL, T, SIZE_SMALL, min_depth=0.2).numpy()
            shuffled = project_inverse_depth(points[order], K_SMALL, T, SIZE_SMALL, min_depth=0.2).numpy()
        finally:
            projection._CPU_FAST_PATH = True
        np.testing.assert_array_equal(ours > 0, ref > 0)
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=0)
        np.testing.assert_array_equal(shuffled, ours)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 40))
def test_batched_random_clouds_equal_the_per_frame_reference(seed, n):
    """Every frame of a B×N batch is projected with its own T and only its own valid points: a point at a frame's
    end (all are in view here) attributed to the next frame would show. Oracle: the float64 brute force per frame."""
    rng = np.random.default_rng(seed)
    B = 3
    points = np.concatenate([rng.uniform(-1, 1, (B, n, 2)), rng.uniform(1.5, 4, (B, n, 1)),
                             rng.uniform(0, 1, (B, n, 1))], axis=2)
    Ts = np.tile(np.eye(4), (B, 1, 1))
    Ts[:, :3, 3] = rng.uniform(-0.3, 0.3, (B, 3))
    valid = rng.uniform(size=(B, n)) < 0.8
    valid[:, -1] = True  # each frame's last point counts
    for fast in (True, False):
        projection._CPU_FAST_PATH = fast
        try:
            ours = project_inverse_depth(points, K_SMALL, Ts, SIZE_SMALL, min_depth=0.2, valid=valid).numpy()
        finally:
            projection._CPU_FAST_PATH = True
        for b in range(B):
            ref = reference_inverse_depth(points[b][valid[b]], K_SMALL, Ts[b], SIZE_SMALL, min_depth=0.2)
            np.testing.assert_array_equal(ours[b] > 0, ref > 0)
            np.testing.assert_allclose(ours[b], ref, rtol=1e-12, atol=0)


def test_the_default_min_depth_is_10_cm(path):
    image = project_small([at_pixel(2, 2, 0.1), at_pixel(6, 5, 0.0999)])
    assert image[2, 2] == 10.0 and image[5, 6] == 0


def test_project_points_matches_the_pinhole_model(kitti):
    K, T, _, scans, _ = kitti
    p = scans[0][:1000]
    uv, z = project_points(torch.from_numpy(p).double(), K, T)
    cam = p[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    pix = cam @ K.T
    np.testing.assert_allclose(z.numpy(), cam[:, 2], rtol=1e-12)
    np.testing.assert_allclose(uv.numpy(), pix[:, :2] / pix[:, 2:], rtol=1e-9, atol=1e-9)
    # broadcasting: two point sets, one K, two T
    uv2, z2 = project_points(torch.from_numpy(np.stack([p, p])), K, np.stack([T, T]))
    assert uv2.shape == (2, 1000, 2) and z2.shape == (2, 1000) and uv2.dtype == torch.float32


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"points": np.zeros((5, 2))}, "points"),
    ({"points": np.zeros((5, 4), np.int32)}, "points"),
    ({"points": np.zeros((2, 3, 5, 4))}, "points"),
    ({"K": np.eye(4)}, "^K: "),  # anchored: "K / T_cam_velo: batch" would match "K" too
    ({"T_cam_velo": np.eye(3)}, "^T_cam_velo: "),
    ({"image_size": (0, 10)}, "image_size"),
    ({"image_size": (8, 10, 3)}, "image_size"),
    ({"image_size": (8.5, 10)}, "image_size"),  # not truncated to 8 rows
    ({"min_depth": 0.0}, "min_depth"),
    ({"valid": np.ones(4, bool)}, "valid"),
    ({"valid": np.ones(5, np.float32)}, "valid"),
    ({"T_cam_velo": np.stack([np.eye(4)] * 2)}, "batch"),
])
def test_bad_input_names_the_argument(kwargs, match):
    args = {"points": np.zeros((5, 4)), "K": K_SMALL, "T_cam_velo": np.eye(4), "image_size": SIZE_SMALL}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        project_inverse_depth(**args)


# ----------------------------------------------------------------------------------------- densify


@pytest.mark.parametrize("kernel", [1, 3, 5, (7, 3), (1, 5)])
@pytest.mark.parametrize("shape", [(30, 41), (2, 30, 41), (2, 1, 30, 41)])
def test_densify_equals_max_pool2d(kernel, shape):
    depth = torch.zeros(shape, dtype=torch.float64)
    flat = depth.view(-1)
    flat[torch.randperm(flat.numel())[:100]] = torch.rand(100, dtype=torch.float64) + 0.01
    kh, kw = (kernel, kernel) if isinstance(kernel, int) else kernel
    expected = F.max_pool2d(depth.reshape(-1, 1, 30, 41), (kh, kw), 1, (kh // 2, kw // 2)).view(shape)
    assert torch.equal(densify(depth, kernel), expected)
    assert torch.equal(densify(depth.float(), kernel), expected.float())
    in_place = depth.clone()
    assert densify(in_place, kernel, out=in_place) is in_place
    assert torch.equal(in_place, expected)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_densify_nan_spreads_as_max_pool2d_regression(dtype):
    """cv2.dilate moved a NaN pixel (a depth map with holes as NaN) one pixel off its window and dropped it from
    its neighbours, where max_pool2d (the GPU's densify) spreads it over the window: CPU and GPU disagreed."""
    depth = torch.zeros(2, 7, 9, dtype=dtype)
    depth[0, 3, 3], depth[0, 3, 5], depth[1, 2, 2] = math.nan, 2.0, 0.5
    expected = F.max_pool2d(depth[:, None], 3, 1, 1)[:, 0]
    assert expected[0, 2:5, 2:5].isnan().all() and expected[1].isfinite().all()  # the oracle's own meaning
    torch.testing.assert_close(densify(depth, 3), expected, equal_nan=True)
    in_place = depth.clone()
    assert densify(in_place, 3, out=in_place) is in_place
    torch.testing.assert_close(in_place, expected, equal_nan=True)


def test_densify_keeps_the_nearest_point_and_the_real_frame(kitti):
    depth = torch.zeros(9, 9)
    depth[4, 4], depth[4, 6] = 0.1, 0.5  # far (10 m) and near (2 m) neighbours
    dense = densify(depth, 5)
    assert dense[4, 4] == 0.5  # the far point's own pixel shows the near point 2 px away
    assert dense[4, 8] == 0.5 and dense[4, 3] == 0.1 and dense[4, 1] == 0 and dense[0, 0] == 0
    K, T, size, scans, _ = kitti
    sparse = project_inverse_depth(scans[0], K, T, size)
    dense = densify(sparse)
    assert torch.equal(dense, F.max_pool2d(sparse[None, None], 5, 1, 2)[0, 0])
    assert (dense > 0).sum() > 5 * (sparse > 0).sum()  # the 5×5 window fills the gaps between rings
    assert sparse.equal(project_inverse_depth(scans[0], K, T, size))  # not modified without out=


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"kernel": 4}, "kernel"),
    ({"kernel": (3, 0)}, "kernel"),
    ({"depth": torch.zeros(2, 3, 8, 8)}, "depth"),
    ({"depth": torch.zeros(8, 8, dtype=torch.int32)}, "depth"),
    ({"out": torch.zeros(8, 9)}, "out"),
])
def test_densify_bad_input(kwargs, match):
    args = {"depth": torch.zeros(8, 8), "kernel": 3}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        densify(**args)


def test_batch_mistakes_are_named_regression():
    """points_in_view of a B×N×4 batch was a torch indexing error, and a batch of 2 K with 3 T a NumPy broadcast
    error from inside the projection."""

    K = np.array([[100.0, 0, 50], [0, 100.0, 20], [0, 0, 1]])
    points = torch.rand(2, 10, 4)
    with pytest.raises(ValueError, match=r"points: expected one scan N×3 or N×4, got shape \(2, 10, 4\)"):
        points_in_view(points, K, np.eye(4), (40, 100), 1.0)
    with pytest.raises(ValueError, match="K / T_cam_velo: batches of 2 and 3"):
        project_inverse_depth(torch.rand(3, 10, 4), np.stack([K, K]), np.stack([np.eye(4)] * 3), (40, 100))


def test_an_infinite_point_in_view_is_dropped_without_numpy_warnings_regression():
    """A point at (inf, 0, 0) passes the loose field-of-view test (inf <= inf), and its pixel inf / inf printed
    NumPy's "invalid value encountered in divide" from every Cascade.run."""
    import warnings

    points = np.array([[10.0, 1.0, 0.5, 0.1], [np.inf, 0.0, 0.0, 0.1], [np.inf, 1.0, 1.0, 0.2]], np.float32)
    K = np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        depth = project_inverse_depth(points, K, T, (375, 1242))
    assert int((depth > 0).sum()) == 1 and float(depth.max()) == pytest.approx(0.1)


def test_points_in_view_does_not_count_a_point_with_a_nan_reflectance_regression():
    """A point with finite x, y, z and a NaN or inf reflectance is not drawn (any non-finite column drops a point),
    yet points_in_view counted it: 3 in view for an image that shows 1."""
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 2.0, np.nan], [0.2, 0.0, 2.0, np.inf], [0.4, 0.0, 2.0, 0.5]])
    for fast in (True, False):
        projection._CPU_FAST_PATH = fast
        try:
            shown = int((project_inverse_depth(pts, K, np.eye(4), (8, 10)) > 0).sum())
        finally:
            projection._CPU_FAST_PATH = True
        assert shown == 1
    assert points_in_view(pts, K, np.eye(4), (8, 10), 0.1) == 1
    assert points_in_view(torch.from_numpy(pts), K, np.eye(4), (8, 10), 0.1) == 1
    assert int((project_inverse_depth(pts[:, :3], K, np.eye(4), (8, 10)) > 0).sum()) == 3  # as documented


def test_reversed_numpy_points_are_projected_regression():
    """points[::-1] (a negative stride) ended in torch's "At least one stride in the given numpy array is negative"
    ValueError, naming no argument; it projects as its copy does."""
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 2.0, 0.1], [0.2, 0.0, 2.0, 0.2], [0.4, 0.1, 2.5, 0.5]])
    expected = project_inverse_depth(pts[::-1].copy(), K, np.eye(4), (8, 10))
    torch.testing.assert_close(project_inverse_depth(pts[::-1], K, np.eye(4), (8, 10)), expected, rtol=0, atol=0)
    assert points_in_view(pts[::-1], K, np.eye(4), (8, 10), 0.1) == 3


def test_points_in_view_uses_the_projections_pixel_convention_and_inclusive_min_depth():
    """points_in_view gates calibrate / monitor / check (MIN_POINTS_IN_VIEW): it must count exactly the points
    project_inverse_depth would place — col = floor(u + 0.5) in [0, W), z >= min_depth — hand-placed on the
    borders (K = I, T = I: u = x / z)."""

    size, z = (20, 30), 2.0  # H, W

    def count(u: float, v: float, depth: float = z, min_depth: float = 1.0) -> int:
        return points_in_view(torch.tensor([[u * depth, v * depth, depth]], dtype=torch.float64), np.eye(3),
                              np.eye(4), size, min_depth)

    assert count(-0.5, 5.0) == 1 and count(-0.51, 5.0) == 0  # the first column covers [-0.5, 0.5)
    assert count(29.49, 5.0) == 1 and count(29.5, 5.0) == 0  # the last column ends at W - 0.5
    assert count(5.0, -0.5) == 1 and count(5.0, -0.51) == 0
    assert count(5.0, 19.49) == 1 and count(5.0, 19.5) == 0
    assert count(29.7, 19.7) == 0  # nearest centre 30 / 20: out (floor(u) would say 29 / 19, in)
    assert count(-0.3, -0.3) == 1  # floor(u) = -1 would drop it
    assert count(5.0, 5.0, depth=1.0, min_depth=1.0) == 1  # min_depth inclusive, as in the projection
    assert count(5.0, 5.0, depth=0.99, min_depth=1.0) == 0

    def count_odd(u: float, v: float) -> int:  # an odd size (KITTI's 375 rows): halves round up, not to even
        return points_in_view(torch.tensor([[u, v, 1.0]], dtype=torch.float64), np.eye(3), np.eye(4), (21, 31), 0.5)

    assert count_odd(30.5, 5.0) == 0 and count_odd(5.0, 20.5) == 0  # round-half-to-even would say col 30 / row 20
    assert count_odd(29.5, 19.5) == 1
    # and on a cloud, the same number as the brute-force rule of the reference
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-4, 4, (400, 2)), rng.uniform(-1, 8, (400, 1))], axis=1)
    cam = pts @ K_SMALL.T
    with np.errstate(divide="ignore", invalid="ignore"):
        col, row = np.floor(cam[:, 0] / cam[:, 2] + 0.5), np.floor(cam[:, 1] / cam[:, 2] + 0.5)
    expected = int(((pts[:, 2] >= 0.5) & (col >= 0) & (col < SIZE_SMALL[1]) & (row >= 0) & (row < SIZE_SMALL[0])).sum())
    assert 0 < expected < 400
    assert points_in_view(pts, K_SMALL, np.eye(4), SIZE_SMALL, 0.5) == expected
