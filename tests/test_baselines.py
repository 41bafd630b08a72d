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


def ring_scan(box_range: float = 10.0, shuffle: bool = False, box_rings: tuple[int, ...] = (0, 1),
              stagger_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Four rings (elevations -3°, -1°, 1°, 3°; 0.2° azimuth steps, each -180° → 180°, the odd rings shifted by
    ``stagger_deg``) seeing a wall at 20 m, and in the ``box_rings`` (two adjacent ones) a box at ``box_range`` for
    azimuths 10°-20°. Returns the points and the oracle weights of ring_weights (defaults): with gap
    g = 20 - box_range, sqrt(g) at the box's two side points on each of its rings if g >= 1 m, and at every box
    point of a box ring next to a wall ring (above or below) if also g >= 0.3 · box_range."""
    gap = 20.0 - box_range
    points, weights = [], []
    for k, el in enumerate(np.radians([-3.0, -1.0, 1.0, 3.0])):
        az = np.radians(np.arange(-180, 180, 0.2) + 0.1 + stagger_deg * (k % 2))
        box = (az > np.radians(10)) & (az < np.radians(20)) & (k in box_rings)
        r = np.where(box, box_range, 20.0)
        points.append(np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1))
        w = np.zeros(len(az))
        if k in box_rings and gap >= 1:
            w[np.flatnonzero(box)[[0, -1]]] = math.sqrt(gap)
        next_to_wall = any(0 <= k + s <= 3 and k + s not in box_rings for s in (-1, 1))
        if k in box_rings and next_to_wall and gap >= max(1, 0.3 * box_range):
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


# box at 15 m: gap 5 m >= 0.3 × 15 m (the near point's range), < 0.3 × 20 m (the far one's)
@pytest.mark.parametrize("box_range", [10.0, 15.0, 16.0])
@pytest.mark.parametrize("box_rings", [(0, 1), (1, 2), (2, 3)], ids=["bottom", "middle", "top"])
@pytest.mark.parametrize("stagger_deg", [0.0, 0.07])  # rings' azimuths 0.07° apart: still vertical neighbours
def test_vertical_neighbours_above_and_below_match_the_oracle(box_range, box_rings, stagger_deg):
    points, expected = ring_scan(box_range, box_rings=box_rings, stagger_deg=stagger_deg)
    np.testing.assert_allclose(edge.ring_weights(points), expected, atol=1e-4)


def test_a_ring_end_is_not_the_next_rings_neighbour():
    """Along-ring neighbours stay within a ring: a ring of 10 m beside one of 20 m has no along-ring discontinuity."""
    az = np.radians(np.arange(-180, 180, 0.2) + 0.1)
    points = np.concatenate([np.stack([r * np.cos(az), r * np.sin(az), np.full(len(az), z)], 1)
                             for r, z in ((10.0, -0.2), (20.0, 0.2))])
    assert len(np.unique(edge.ring_labels(points))) == 2
    assert (edge.ring_weights(points, vertical=False) == 0).all()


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


def test_nelder_mead_stops_on_two_percent_of_a_step_not_only_on_the_score():
    """Scores near 1e6 make the relative score tolerance (1e-6) 1 score unit, met from the start; the simplex must
    still shrink to 2 % of the grid's last step (0.125° / 1.25 cm): measured 0.0006° / 0.04 mm, where stopping at
    the start's one step leaves the grid's 0.07° / 5 mm."""
    T_gt = params_to_se3(torch.tensor([0.1, -1.4, 1.6, 0.3, -0.1, -0.2], dtype=torch.float64))
    phi = params_to_se3(torch.tensor([math.radians(1.5), -math.radians(1), math.radians(2), 0.15, -0.1, 0.12],
                                     dtype=torch.float64))
    scale = torch.tensor([180 / math.pi] * 3 + [10.0] * 3, dtype=torch.float64)

    def objective(T: torch.Tensor) -> torch.Tensor:
        return 1e6 - ((se3_to_params(se3_inverse(T_gt) @ T) * scale) ** 2).sum(-1)

    err = pose_error(torch.from_numpy(maximize(objective, T_gt @ phi, SearchConfig()).T_hat), T_gt)
    assert float(err["angle_deg"]) < 0.005 and float(err["translation_m"]) < 0.0005, err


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


# ------------------------------------------------------------------ hand-made frames, float64 oracles

# Camera frame = LiDAR frame (T_init = I), 8 px focal length, principal point (4, 4), a 20×30 image; a point
# (x, y, z) lands on pixel u = 8 x / z + 4, v = 8 y / z + 4, exact in binary for the values used below.
K_TINY = np.array([[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]])
SIZE_TINY = (20, 30)
# (x, y, z, value): on pixel (row 3, col 6), (8, 12), one pixel right of the image (col 30, row 4: within the
# 150 px margin), 300 px right of it (outside the margin), and on (4, 6) but 0.25 m deep (closer than 0.5 m)
POINTS_TINY = np.array([[0.25, -0.125, 1, 2.0], [1.0, 0.5, 1, 1.0], [3.25, 0, 1, 3.0], [40, 0, 1, 5.0],
                        [0.0625, 0, 0.25, 7.0]])


def shift_x(*dx: float) -> torch.Tensor:
    """Candidates T_init · S(δ) with T_init = I and δ a shift along x (metres): 8 px per 1 m at depth 1 m."""
    delta = np.zeros((len(dx), 6))
    delta[:, 3] = dx
    return candidates(torch.eye(4, dtype=torch.float64), delta)


def tiny_edge_frame() -> edge.EdgeFrame:
    idt = np.random.default_rng(4).uniform(0, 1, SIZE_TINY).astype(np.float32)
    return edge.EdgeFrame(idt, POINTS_TINY[:, :3].astype(np.float32), POINTS_TINY[:, 3].astype(np.float32),
                          K_TINY, "tiny")


def test_edge_score_is_the_weighted_mean_idt_over_the_edge_points_near_the_view():
    """J = Σ X D / Σ X, the sum over the points within the margin of the image under T_init and deeper than 0.5 m:
    the one just outside the image counts in the total (weight 3) and scores once a candidate brings it in."""
    f = tiny_edge_frame()
    D = f.idt.astype(np.float64)
    J = edge.EdgeObjective([f], np.eye(4))(shift_x(0.0, -0.25)).numpy()  # -0.25 m: 2 px left
    np.testing.assert_allclose(J, [(2 * D[3, 6] + D[8, 12]) / 6, (2 * D[3, 4] + D[8, 10] + 3 * D[4, 28]) / 6],
                               rtol=1e-5)
    J0 = edge.EdgeObjective([f], np.eye(4), margin_px=0)(shift_x(0.0, -0.25)).numpy()  # in the image only
    np.testing.assert_allclose(J0, [(2 * D[3, 6] + D[8, 12]) / 3, (2 * D[3, 4] + D[8, 10]) / 3], rtol=1e-5)


def test_scores_do_not_depend_on_how_candidates_are_chunked(monkeypatch):
    f = tiny_edge_frame()
    T = shift_x(0.0, -0.125, -0.25, 0.125, 0.25)
    objective = edge.EdgeObjective([f], np.eye(4))
    whole = objective(T)
    monkeypatch.setattr(edge, "CHUNK", 2 * objective.stack.n_points)  # two candidates per chunk
    torch.testing.assert_close(objective(T), whole, rtol=0, atol=0)
    torch.testing.assert_close(whole, torch.cat([objective(t[None]) for t in T]), rtol=0, atol=0)


def test_estimates_score_with_their_own_options():
    """estimate's score is its objective's at T_hat, with the options it was given (one evaluation, no search)."""
    T, once = np.eye(4), SearchConfig(max_grid_iterations=0, fine=None)
    f = tiny_edge_frame()
    r = edge.estimate([f], T, once, margin_px=0)
    assert r.n_evals == 1 and r.score == float(edge.EdgeObjective([f], T, margin_px=0)(shift_x(0.0)))
    m = tiny_mi_frames()
    r = mi.estimate(m, T, once, bins=4, bandwidth=2.0, max_points=3)
    assert r.score == float(mi.MIObjective(m, T, bins=4, bandwidth=2.0, max_points=3)(shift_x(0.0)))


def test_edge_prepare_passes_its_options_on(synthetic_frames):
    f = synthetic_frames[0]
    p = edge.prepare([f], alpha=0.5, gamma=0.8, power=1.0, min_gap=2.0, vertical=False)[0]
    from regnet_pl.alignment import image_edge_idt

    np.testing.assert_array_equal(p.idt, image_edge_idt(f.image, 0.5, 0.8))
    w = edge.ring_weights(f.points, power=1.0, min_gap=2.0, vertical=False)
    np.testing.assert_array_equal(p.weights, w[w > 0].astype(np.float32))
    np.testing.assert_array_equal(p.points, f.points[w > 0, :3])


def test_in_view_bounds_are_inclusive_of_the_margin_and_exclusive_of_min_depth():
    """K = I, T = I: a point (x, y, 1) lands on u = x, v = y. A 7×11 image with a 2 px margin keeps u in [-2, 12]
    and v in [-2, 8], and depths above 0.5 m."""
    from regnet_pl.baselines.optimize import in_view

    pts = np.array([[12, 0, 1], [12.5, 0, 1], [-2, 0, 1], [-2.5, 0, 1], [0, 8, 1], [0, 8.5, 1], [0, -2, 1],
                    [0, -2.5, 1], [0, 0, 0.5], [0, 0, 0.5001]])
    keep = in_view(pts, np.eye(3), torch.eye(4, dtype=torch.float64), (7, 11), 2.0, 0.5)
    assert keep.tolist() == [True, False, True, False, True, False, True, False, False, True]


def test_padding_never_lands_in_the_image_even_with_the_lidar_in_front_of_the_camera():
    """The zero columns that pad a frame with fewer points stay outside the image (grid 4) for any candidate —
    here one that puts the LiDAR's origin 5 m in front of the camera, in the middle of the image."""
    image = np.ones((7, 11), np.float32)
    K = np.array([[9.0, 0, 5.0], [0, 8.0, 3.0], [0, 0, 1]])
    stack = FrameStack.build([image, image], [np.array([[0, 0, 1.0], [0.1, 0, 1], [0, 0.1, 1]], np.float32),
                                             np.array([[0, 0, 1.0]], np.float32)], [K, K], ["a", "b"])
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 2, 3] = 5.0
    grid = stack.grid(T, min_depth=0.5)
    assert (grid[1, 0, :, 1:] == 4).all() and (grid[:, 0, :, :1].abs() <= 1).all()
    assert stack.sample(grid)[1, 0].tolist() == [1.0, 0.0, 0.0]


def test_grid_puts_points_closer_than_min_depth_outside():
    """A point 0.3 m in front of the camera on pixel (row 4, col 6) is in the image with min_depth 0.1 m and at 4
    (outside, sampled 0) with 0.5 m, whichever candidate brought it there."""
    stack = FrameStack.build([np.ones(SIZE_TINY, np.float32)], [np.array([[0.075, 0, 0.3]], np.float32)], [K_TINY],
                             ["tiny"])
    T = torch.eye(4, dtype=torch.float64)[None]
    np.testing.assert_allclose(stack.grid(T, 0.1)[0, 0, :, 0].numpy(), [2 * 6 / 29 - 1, 2 * 4 / 19 - 1], rtol=1e-6)
    assert (stack.grid(T, 0.5) == 4).all() and stack.sample(stack.grid(T, 0.5)).item() == 0


# ------------------------------------------------------------------------- grid search bookkeeping


def test_search_steps_are_radians_then_metres():
    s = SearchConfig(rotation_step_deg=2.0, translation_step_m=0.3, min_rotation_step_deg=0.5,
                     min_translation_step_m=0.01)
    np.testing.assert_array_equal(s.steps(), [math.radians(2.0)] * 3 + [0.3] * 3)
    np.testing.assert_array_equal(s.min_steps(), [math.radians(0.5)] * 3 + [0.01] * 3)


def test_a_flat_objective_halves_the_steps_until_both_are_below_their_minimum():
    """Ties keep the current δ and halve the steps, 728 neighbours per iteration. Rotation 1° (min 1°) is below its
    minimum after one halving, translation 0.1 m (min 0.0125 m, reached, not passed, after three) after four:
    four grid iterations, then the search stops; ``max_grid_iterations`` caps them."""
    flat = SearchConfig(rotation_step_deg=1.0, min_rotation_step_deg=1.0, translation_step_m=0.1,
                        min_translation_step_m=0.0125, fine=None)
    r = maximize(lambda T: torch.zeros(len(T), dtype=torch.float64), np.eye(4), flat)
    assert r.n_evals == 1 + 4 * 728 and r.delta.tolist() == [0.0] * 6 and r.score == r.score_init == 0
    r = maximize(lambda T: torch.zeros(len(T), dtype=torch.float64), np.eye(4), replace(flat, max_grid_iterations=2))
    assert r.n_evals == 1 + 2 * 728


def test_search_config_rejects_zero_and_non_finite_steps_and_counts():
    for bad in ({"min_translation_step_m": 0.0}, {"translation_step_m": math.inf}, {"rotation_step_deg": math.nan},
                {"max_grid_iterations": -1}, {"fine_max_evals": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SearchConfig(**bad)


# ------------------------------------------------------------------------------------------------ MI


def tiny_mi_frames() -> list[mi.MIFrame]:
    """Two frames of the tiny rig: grey values chosen at the points' pixels; reflectances 0.1-2.0."""
    grey = np.zeros(SIZE_TINY, np.float32)
    grey[3, 6], grey[8, 12], grey[3, 4], grey[8, 10], grey[4, 28] = 96, 112, 255, 200, 30
    pts = POINTS_TINY[:, :3].astype(np.float32)
    a = mi.MIFrame(grey, pts, np.array([0.1, 0.4, 0.8, 1.0, 0.2], np.float32), K_TINY, "a")
    b = mi.MIFrame(grey[::-1].copy(), pts[:3], np.array([0.3, 2.0, 1.5], np.float32), K_TINY, "b")
    return [a, b]


def mi_histogram_oracle(frames: list[mi.MIFrame], dx: float, B: int) -> np.ndarray:
    """The module docstring's histogram by hand, float64: reflectance bin floor(r / top · B) (at most B - 1) with
    top the 99.5th percentile over the frames; grey g at g · B / 256 - 0.5 in bins (centres at integers, clamped to
    [0, B - 1]), its count split linearly between the two nearest; only points in the image and deeper than 0.5 m."""
    top = np.quantile(np.concatenate([f.reflectance for f in frames]).astype(np.float64), 0.995)
    H = np.zeros((B, B))
    for f in frames:
        for (x, y, z), r in zip(f.points.astype(np.float64), f.reflectance.astype(np.float64), strict=True):
            u, v = 8 * (x + dx) / z + 4, 8 * y / z + 4
            if z <= 0.5 or not (0 <= u <= SIZE_TINY[1] - 1 and 0 <= v <= SIZE_TINY[0] - 1):
                continue
            row = min(int(np.clip(r / top, 0, 1) * B), B - 1)
            g = min(max(f.grey[int(v), int(u)] * B / 256 - 0.5, 0), B - 1)
            low = math.floor(g)
            H[row, low] += 1 - (g - low)
            if g > low:
                H[row, low + 1] += g - low
    return H


def test_mi_histograms_match_the_oracle():
    frames = tiny_mi_frames()
    objective = mi.MIObjective(frames, np.eye(4), bins=4)
    H = objective.histograms(shift_x(0.0, -0.25)).numpy()
    for c, dx in enumerate((0.0, -0.25)):
        expected = mi_histogram_oracle(frames, dx, 4)
        np.testing.assert_allclose(H[c], expected, atol=1e-5)
    assert H[0].sum() == 4 and H[1].sum() == 6  # in the image: 2 points of each frame, then 3 of each


def gaussian_smoother(B: int, bandwidth: float) -> np.ndarray:
    i = np.arange(B, dtype=np.float64)
    G = np.exp(-0.5 * ((i[:, None] - i[None]) / bandwidth) ** 2)
    return G / G.sum(1, keepdims=True)


def mi_oracle(joint: np.ndarray) -> float:
    p = joint / joint.sum()
    px, py = p.sum(1), p.sum(0)
    return float(sum(p[i, j] * math.log(p[i, j] / (px[i] * py[j])) for i in range(p.shape[0])
                     for j in range(p.shape[1]) if p[i, j] > 0))


@pytest.mark.parametrize("bandwidth", [None, 0.7, 2.0])
def test_mi_score_is_the_mi_of_the_smoothed_histogram(bandwidth):
    """MI (nats) of K H Kᵀ, K the row-normalised Gaussian of ``bandwidth`` bins, applied on both axes."""
    frames = tiny_mi_frames()
    scores = mi.MIObjective(frames, np.eye(4), bins=4, bandwidth=bandwidth)(shift_x(0.0, -0.25)).numpy()
    for c, dx in enumerate((0.0, -0.25)):
        H = mi_histogram_oracle(frames, dx, 4)
        if bandwidth is not None:
            G = gaussian_smoother(4, bandwidth)
            H = G @ H @ G.T
        assert scores[c] == pytest.approx(mi_oracle(H), rel=1e-5, abs=1e-9)


def test_mutual_information_of_a_small_joint_by_hand():
    joint = torch.tensor([[1.0, 2.0, 0.0], [3.0, 4.0, 5.0]], dtype=torch.float64)
    expected = mi_oracle(joint.numpy())
    assert float(mi.mutual_information(joint)) == pytest.approx(expected, rel=1e-12)
    assert float(mi.mutual_information(joint.T)) == pytest.approx(expected, rel=1e-12)
    # by hand: p = joint / 15, rows 3/15 and 12/15, columns 4/15, 6/15, 5/15
    assert expected == pytest.approx(sum(n / 15 * math.log(n * 15 / (r * c)) for n, r, c in
                                         ((1, 3, 4), (2, 3, 6), (3, 12, 4), (4, 12, 6), (5, 12, 5))), rel=1e-12)


def test_mi_spreads_max_points_as_every_kth_point():
    """stride = ceil(points within the margin / max_points), every stride-th of each frame's: 3 + 3 points here."""
    frames = tiny_mi_frames()
    all_of_them = mi.MIObjective(frames, np.eye(4), max_points=6).stack.points_h
    torch.testing.assert_close(all_of_them[0, :3].T, torch.from_numpy(frames[0].points[:3]))
    torch.testing.assert_close(all_of_them[1, :3].T, torch.from_numpy(frames[1].points[:3]))
    every_2nd = mi.MIObjective(frames, np.eye(4), max_points=5).stack.points_h
    torch.testing.assert_close(every_2nd[0, :3].T, torch.from_numpy(frames[0].points[[0, 2]]))
    torch.testing.assert_close(every_2nd[1, :3].T, torch.from_numpy(frames[1].points[[0, 2]]))


def test_mi_prepare_keeps_the_returns_of_non_zero_reflectance_and_the_rgb_grey(synthetic_frames):
    f = synthetic_frames[0]
    points = f.points.copy()
    points[::3, 3] = 0
    image = np.zeros_like(f.image)
    image[..., 0], image[..., 2] = 255, 100  # grey 0.299 · 255 + 0.114 · 100 = 87.6
    p = mi.prepare([Frame(image, points, f.K, f.T_cam_velo, "x")])[0]
    assert len(p.points) == (points[:, 3] > 0).sum() and (p.reflectance > 0).all()
    np.testing.assert_array_equal(p.points, points[points[:, 3] > 0, :3])
    assert np.all(np.abs(p.grey - 0.299 * 255 - 0.114 * 100) <= 0.5)
    # a scan whose returns are nearly all of reflectance 0 still has a channel: its 99.5th percentile is of the rest
    sparse = points.copy()
    sparse[:, 3] = 0
    sparse[:10, 3] = 0.5
    assert len(mi.prepare([Frame(f.image, sparse, f.K, f.T_cam_velo, "sparse")])[0].points) == 10


def test_mi_objective_rejects_bad_options():
    frames = tiny_mi_frames()
    for options, name in (({"bins": 1}, "bins"), ({"bandwidth": 0.0}, "bandwidth"), ({"max_points": 0}, "max_points")):
        with pytest.raises(ValueError, match=name):
            mi.MIObjective(frames, np.eye(4), **options)
