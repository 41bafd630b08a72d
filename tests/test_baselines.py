"""regnet_pl.baselines: edge alignment (Levinson & Thrun) and mutual information (Pandey et al.)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from regnet_pl import baselines
from regnet_pl.baselines import edge, mi
from regnet_pl.baselines.optimize import FrameStack, SearchConfig, candidates, maximize
from regnet_pl.data.decalibration import read_perturbations
from regnet_pl.data.frame import DataError, Frame
from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.data.rig import open_source
from regnet_pl.data.synthetic import generate
from regnet_pl.geometry import params_to_se3, pose_error, se3_inverse, se3_to_params
from regnet_pl.projection import project_points

REPO = Path(__file__).resolve().parents[1]
PERTURBATIONS = REPO / "conf" / "perturbations"


# ------------------------------------------------------------------------------------------- data


@pytest.fixture(scope="module")
def synthetic_frames(tmp_path_factory) -> list[Frame]:
    folder = generate(tmp_path_factory.mktemp("synth"), drives=1, frames=3, seed=3, progress=False)[0]
    source = open_source(folder)
    return [source[i] for i in range(len(source))]


@pytest.fixture(scope="module")
def kitti_frames(kitti_sample_root: Path) -> list[Frame]:
    return list(KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown"))


@pytest.fixture(scope="module")
def prepared(synthetic_frames, kitti_frames):
    """Per-frame data of both methods on both data sets, computed once for the module."""
    return {(m, name): baselines.prepare(m, frames) for m in ("edge", "mi")
            for name, frames in (("synthetic", synthetic_frames), ("kitti", kitti_frames))}


@pytest.fixture(scope="module")
def T_gt(synthetic_frames, kitti_frames) -> dict[str, torch.Tensor]:
    """The reference calibration of each data set (one rig each)."""
    return {"synthetic": torch.from_numpy(synthetic_frames[0].T_cam_velo),
            "kitti": torch.from_numpy(kitti_frames[0].T_cam_velo)}


def ring_scan(box_range: float = 10.0, shuffle: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Four rings (elevations -3°, -1°, 1°, 3°; 0.2° azimuth steps, each -180° → 180°) seeing a wall at
    20 m, and in the lower two rings a box at ``box_range`` for azimuths 10°-20°. Returns the points and
    the oracle weights of ring_weights (defaults): with gap g = 20 - box_range, sqrt(g) at the box's two
    side points on each of its rings if g >= 1 m, and at every box point of the upper box ring (the wall
    lies above it) if also g >= 0.3 · box_range."""
    az = np.radians(np.arange(-180, 180, 0.2) + 0.1)
    gap = 20.0 - box_range
    points, weights = [], []
    for k, el in enumerate(np.radians([-3.0, -1.0, 1.0, 3.0])):
        box = (az > np.radians(10)) & (az < np.radians(20)) & (k < 2)
        r = np.where(box, box_range, 20.0)
        points.append(np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1))
        w = np.zeros(len(az))
        if k < 2 and gap >= 1:
            w[np.flatnonzero(box)[[0, -1]]] = math.sqrt(gap)
        if k == 1 and gap >= max(1, 0.3 * box_range):
            w[box] = math.sqrt(gap)
        weights.append(w)
    points, weights = np.concatenate(points), np.concatenate(weights)
    if shuffle:
        perm = np.random.default_rng(0).permutation(len(points))
        points, weights = points[perm], weights[perm]
    return points.astype(np.float32), weights


def decalibration(axis: int, amount: float) -> torch.Tensor:
    """φ for one parameter of [roll, pitch, yaw (rad), x, y, z (m)] in the LiDAR frame."""
    p = torch.zeros(6, dtype=torch.float64)
    p[axis] = amount
    return params_to_se3(p)


# ------------------------------------------------------------------------------------- LiDAR side


@pytest.mark.parametrize("box_range", [10.0, 16.0, 19.5])  # gap 10 m: both kinds; 4 m: ring only; 0.5 m: none
@pytest.mark.parametrize("shuffle", [False, True], ids=["scan-order", "unordered"])
def test_ring_weights_match_the_oracle(box_range, shuffle):
    # ordered: rings from the azimuth wraps; shuffled: from elevation bands — the same weights
    points, expected = ring_scan(box_range, shuffle)
    np.testing.assert_allclose(edge.ring_weights(points), expected, atol=1e-4)


def test_levinson_weights_are_along_ring_only():
    points, _ = ring_scan()
    w = edge.ring_weights(points, vertical=False)
    assert (w > 0).sum() == 4  # the box's two silhouette points on each of its two rings
    np.testing.assert_allclose(w[w > 0], math.sqrt(10), rtol=1e-5)


def test_only_the_near_side_of_a_gap_counts():
    points, _ = ring_scan()
    w = edge.ring_weights(points)
    assert w.max() > 0 and np.all(w[np.linalg.norm(points, axis=1) > 15] == 0)


def test_rings_of_real_and_synthetic_scans(synthetic_frames, kitti_frames):
    # synthetic: 64 lasers at exact elevations. KITTI: 64 lasers, the first one split where the sweep
    # starts; its points' elevations vary with range (the lasers sit off the origin), so check azimuths:
    # each ring is one sweep, azimuth increasing in small steps over (nearly) the full circle
    f = synthetic_frames[0]
    labels = edge.ring_labels(f.points)
    assert len(np.unique(labels)) == 64
    el = np.degrees(np.arctan2(f.points[:, 2], np.hypot(f.points[:, 0], f.points[:, 1])))
    assert max(np.ptp(el[labels == k]) for k in range(64)) < 1e-3
    f = kitti_frames[0]
    labels = edge.ring_labels(f.points)
    assert 64 <= len(np.unique(labels)) <= 65
    az = np.degrees(np.arctan2(f.points[:, 1], f.points[:, 0]))
    spans = np.array([np.ptp(az[labels == k]) for k in np.unique(labels)])
    assert (spans > 270).sum() >= 60
    steps = np.diff(az)[labels[1:] == labels[:-1]]
    assert np.median(steps) < 0.3 and (steps > 0).mean() > 0.99


# ------------------------------------------------------------------------------ image look-ups


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_frame_stack_samples_bilinearly_at_the_projection(seed):
    # float64 oracle: project_points, then bilinear interpolation by hand (pixel centres at integers)
    rng = np.random.default_rng(seed)
    H, W = 7, 11
    image = rng.uniform(0, 255, (H, W)).astype(np.float32)
    K = np.array([[9.0, 0, 5.0], [0, 8.0, 3.0], [0, 0, 1]])
    pts = np.stack([rng.uniform(-1.2, 1.2, 40), rng.uniform(-1, 1, 40), rng.uniform(-0.5, 2, 40)], 1)
    stack = FrameStack.build([image], [pts.astype(np.float32)], [K], ["f"])
    T = params_to_se3(torch.tensor(rng.normal(0, 0.05, (3, 6))))
    grid = stack.grid(T, min_depth=0.1)
    values = stack.sample(grid)[0].double().numpy()
    uv, z = project_points(torch.from_numpy(pts), torch.from_numpy(K), T)
    uv, z = uv.numpy(), z.numpy()
    inside = (z > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    # float32 grid against the float64 oracle: ignore points within 1e-3 px of the border
    clear = np.minimum(np.abs(uv - 0).min(-1), np.abs(uv - [W - 1, H - 1]).min(-1)) > 1e-3
    np.testing.assert_array_equal((grid.abs().amax(2)[0].numpy() <= 1)[clear], inside[clear])
    u0 = np.clip(np.floor(uv[..., 0]), 0, W - 2).astype(int)
    v0 = np.clip(np.floor(uv[..., 1]), 0, H - 2).astype(int)
    fu, fv = uv[..., 0] - u0, uv[..., 1] - v0
    im = image.astype(np.float64)
    oracle = ((1 - fu) * (1 - fv) * im[v0, u0] + fu * (1 - fv) * im[v0, u0 + 1]
              + (1 - fu) * fv * im[v0 + 1, u0] + fu * fv * im[v0 + 1, u0 + 1])
    np.testing.assert_allclose(values[inside], oracle[inside], rtol=1e-4, atol=1e-2)
    assert np.all(values[z <= 0.1] == 0)  # behind the camera: outside, never a mirrored pixel


def test_mutual_information_oracles():
    B = 8
    independent = torch.outer(torch.rand(B, dtype=torch.float64), torch.rand(B, dtype=torch.float64))
    assert abs(float(mi.mutual_information(independent))) < 1e-12
    assert float(mi.mutual_information(torch.eye(B, dtype=torch.float64))) == pytest.approx(math.log(B))
    assert float(mi.mutual_information(torch.zeros(B, B, dtype=torch.float64))) == 0


# ------------------------------------------------------------------------------------------ search


def test_maximize_finds_a_known_optimum_and_composes_on_the_right():
    # objective peaked at T_gt; from T_init = T_gt·φ the answer is T_gt, and delta = φ⁻¹ as params
    T_gt = params_to_se3(torch.tensor([0.1, -1.4, 1.6, 0.3, -0.1, -0.2], dtype=torch.float64))
    phi = params_to_se3(torch.tensor([math.radians(1.5), -math.radians(1), math.radians(2), 0.15, -0.1, 0.12],
                                     dtype=torch.float64))
    scale = torch.tensor([180 / math.pi] * 3 + [10.0] * 3, dtype=torch.float64)  # 1° ~ 10 cm

    def objective(T: torch.Tensor) -> torch.Tensor:
        return -((se3_to_params(se3_inverse(T_gt) @ T) * scale) ** 2).sum(-1)

    # the grid alone ends on a lattice of its last step (0.125°, 1.25 cm); the fine stage goes below it
    for fine, angle, translation in ((None, 0.15, 0.015), ("nelder-mead", 0.02, 0.002),
                                     ("powell", 0.02, 0.002)):
        result = maximize(objective, T_gt @ phi, SearchConfig(fine=fine))
        err = pose_error(torch.from_numpy(result.T_hat), T_gt)
        assert float(err["angle_deg"]) < angle and float(err["translation_m"]) < translation, fine
        np.testing.assert_allclose(params_to_se3(torch.from_numpy(result.delta)).numpy(),
                                   se3_inverse(phi).numpy(), atol=translation)
        assert result.score > result.score_init and result.n_evals > 729


def test_search_config_rejects_bad_values():
    with pytest.raises(ValueError, match="rotation_step_deg"):
        SearchConfig(rotation_step_deg=0)
    with pytest.raises(ValueError, match="fine"):
        SearchConfig(fine="bfgs")
    with pytest.raises(ValueError, match="min_rotation_step_deg"):
        SearchConfig(rotation_step_deg=0.1, min_rotation_step_deg=0.2)


# ---------------------------------------------------------------------- the scores' 1-D sweeps

# Sweep each axis of φ over ±2° / ±0.2 m in 17 steps (0.25° / 2.5 cm) around the reference calibration;
# the score must peak within TOLERANCE of 0: 0.25° in rotation, 2.5 cm sideways (y) and in height (z),
# 5 cm along the viewing direction (x), which moves a point by only u·Δx/depth pixels.
TOLERANCE = (0.25, 0.25, 0.25, 0.05, 0.025, 0.025)
SWEEP = np.linspace(-1, 1, 17)


def sweep_peaks(objective, T_gt: torch.Tensor) -> list[float]:
    peaks = []
    for axis in range(6):
        amount = SWEEP * (math.radians(2) if axis < 3 else 0.2)
        delta = np.zeros((len(SWEEP), 6))
        delta[:, axis] = amount
        scores = objective(candidates(T_gt, delta)).numpy()
        best = amount[int(np.argmax(scores))]
        peaks.append(math.degrees(best) if axis < 3 else best)
    return peaks


@pytest.mark.parametrize("data", ["synthetic", "kitti"])
@pytest.mark.parametrize("method", ["edge", "mi"])
def test_score_peaks_at_the_true_calibration(prepared, T_gt, method, data):
    objective = (edge.EdgeObjective if method == "edge" else mi.MIObjective)(prepared[(method, data)],
                                                                             T_gt[data])
    peaks = sweep_peaks(objective, T_gt[data])
    assert all(abs(p) <= tol + 1e-9 for p, tol in zip(peaks, TOLERANCE, strict=True)), peaks


# ------------------------------------------------------------------------ estimates from 2° / 20 cm

# The first rows of the shipped ±2° / ±0.2 m perturbation files (fixed draws: H_init = H_gt·φ). Asserted
# over n rows: in at least n - 1 of them both the geodesic angle error and the translation error norm
# fall, and the median of after / before is at most 0.5 for each of the two. One row may end in a local
# optimum — both methods are local searches, as in the papers (measured: 1 of the 4 synthetic rows for
# the edge method, none elsewhere; median ratios 0.1-0.35). MI on the KITTI sample (slow) reduces the
# angle far more than the translation; there the assertion is on the combined error
# angle / 2° + translation / 0.2 m, with a median ratio of at most 0.7 (measured 0.5).


def check_reduces_error(method: str, frames, T_gt: torch.Tensor, csv: str, rows: int,
                        search: SearchConfig | None = None, combined: bool = False, max_median: float = 0.5,
                        **options) -> None:
    ratios, fell = [], 0
    for phi in read_perturbations(PERTURBATIONS / csv)[:rows]:
        T_init = T_gt @ phi
        result = baselines.estimate(method, frames, T_init, search, **options)
        before, after = pose_error(T_init, T_gt), pose_error(torch.from_numpy(result.T_hat), T_gt)
        if combined:
            r = [float((after["angle_deg"] / 2 + after["translation_m"] / 0.2)
                       / (before["angle_deg"] / 2 + before["translation_m"] / 0.2))]
        else:
            r = [float(after[k] / before[k]) for k in ("angle_deg", "translation_m")]
        ratios.append(r)
        fell += max(r) < 1
        assert result.score >= result.score_init
    assert fell >= rows - 1, ratios
    assert np.all(np.median(ratios, axis=0) <= max_median), ratios


def test_edge_reduces_the_error_on_synthetic_frames(prepared, T_gt):
    check_reduces_error("edge", prepared[("edge", "synthetic")], T_gt["synthetic"],
                        "synthetic_test_2deg_0.2m.csv", rows=4)


def test_edge_reduces_the_error_on_the_kitti_sample(prepared, T_gt):
    check_reduces_error("edge", prepared[("edge", "kitti")][:5], T_gt["kitti"], "kitti_test_2deg_0.2m.csv",
                        rows=4, search=replace(edge.SEARCH, fine=None))


def test_mi_reduces_the_error_on_synthetic_frames(prepared, T_gt):
    check_reduces_error("mi", prepared[("mi", "synthetic")], T_gt["synthetic"],
                        "synthetic_test_2deg_0.2m.csv", rows=2, search=replace(mi.SEARCH, fine=None),
                        max_points=8_000)


@pytest.mark.slow
def test_mi_reduces_the_error_on_the_kitti_sample(prepared, T_gt):
    check_reduces_error("mi", prepared[("mi", "kitti")], T_gt["kitti"], "kitti_test_2deg_0.2m.csv", rows=4,
                        combined=True, max_median=0.7)


def test_estimate_is_deterministic_and_per_frame_matches_joint(prepared, T_gt):
    frames = prepared[("edge", "synthetic")][:1]
    T_init = T_gt["synthetic"] @ decalibration(2, math.radians(1))
    search = SearchConfig(rotation_step_deg=0.5, translation_step_m=0.05, fine=None)
    a = baselines.estimate("edge", frames, T_init, search)
    b = baselines.estimate("edge", frames, T_init, search)
    np.testing.assert_array_equal(a.T_hat, b.T_hat)
    T_hat, results = baselines.estimate_per_frame("edge", frames, T_init[None], search)
    np.testing.assert_array_equal(T_hat[0].numpy(), a.T_hat)
    assert results[0].n_evals == a.n_evals


# ------------------------------------------------------------------------------------ bad input


def test_bad_inputs_fail_clearly(synthetic_frames, prepared):
    f = synthetic_frames[0]
    with pytest.raises(ValueError, match="unknown baseline method"):
        baselines.estimate("sift", [f], f.T_cam_velo)
    with pytest.raises(ValueError, match="T_init"):
        baselines.estimate("edge", prepared[("edge", "synthetic")], np.eye(3))
    with pytest.raises(ValueError, match="rigid"):
        baselines.estimate("edge", prepared[("edge", "synthetic")], 2 * np.eye(4))
    with pytest.raises(TypeError, match="EdgeFrame"):
        edge.estimate(prepared[("mi", "synthetic")], f.T_cam_velo)
    # the scan a kilometre behind the camera: no LiDAR point in view
    behind = torch.from_numpy(f.T_cam_velo) @ decalibration(3, -1000.0)
    with pytest.raises(DataError, match="no LiDAR depth edge"):
        edge.EdgeObjective(prepared[("edge", "synthetic")], behind)
    with pytest.raises(DataError, match="no LiDAR point"):
        mi.MIObjective(prepared[("mi", "synthetic")], behind)
    dark = Frame(f.image, f.points * np.array([1, 1, 1, 0], np.float32), f.K, f.T_cam_velo, "dark")
    with pytest.raises(DataError, match="dark .*reflectance"):
        mi.prepare([dark])
    small = Frame(f.image[:100], f.points, f.K, f.T_cam_velo, "small")
    with pytest.raises(ValueError, match="different sizes"):
        edge.EdgeObjective(edge.prepare([f, small]), f.T_cam_velo)
    with pytest.raises(ValueError, match="expected shape"):
        baselines.estimate_per_frame("edge", prepared[("edge", "synthetic")][:2], f.T_cam_velo)


def test_a_ring_gap_of_exactly_min_gap_counts():
    """A ring gap counts *from* ``min_gap`` (1 m): ranges 10 m then 11 m along a ring weigh the near point 1 ** γ."""
    az = np.radians(0.1) * np.arange(6)
    r = np.array([10.0, 11.0, 11.0, 11.0, 11.0, 11.0])
    points = np.stack([r * np.cos(az), r * np.sin(az), np.zeros(6), np.zeros(6)], 1)
    assert np.linalg.norm(points[:, :3], axis=1).tolist() == r.tolist()  # exact ranges: the gap is exactly 1 m
    assert edge.ring_weights(points, vertical=False).tolist() == [1.0, 0, 0, 0, 0, 0]
