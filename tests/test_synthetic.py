"""Synthetic drives: KITTI raw layout (pykitti, KittiRawDrive), sensors, determinism, atomic writes."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pykitti
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from regnet_pl.data.synthetic import BEAM_ELEVATIONS_DEG, MAX_RANGE_M, Drive, DriveSpec, generate, kitti_rig
from regnet_pl.data.synthetic.cli import main as synth_main
from regnet_pl.data.synthetic.lidar import (
    HDL64E,
    HDL64E_KITTI,
    RANDOM_BOTTOM_DEG,
    RANDOM_GAP_DEG,
    RANDOM_SPLIT_DEG,
    RANDOM_TOP_DEG,
)
from regnet_pl.data.synthetic.raycast import (
    BOX,
    CYLINDER,
    SPHEROID,
    RayGrid,
    cast,
    pinhole_bounds,
    spherical_bounds,
)
from regnet_pl.data.synthetic.rig import KITTI_CAM_TO_CAM, KITTI_VELO_TO_CAM, random_rig
from regnet_pl.data.synthetic.scene import Mat, Primitives, build_scene
from regnet_pl.data.synthetic.writer import MANIFEST, frame_bytes

DATE = "2011_09_26"
FRAMES = 3


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="session")
def kitti_out(tmp_path_factory) -> Path:
    """2 drives × 3 frames, KITTI rig, seed 0 (the `tiny` preset)."""
    root = tmp_path_factory.mktemp("synth_kitti")
    generate(root, drives=2, frames=FRAMES, seed=0, progress=False)
    return root


@pytest.fixture(scope="session")
def random_out(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_random")
    generate(root, drives=2, frames=1, seed=1, rig="random", progress=False)
    return root


def _project(points: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z) of the points in front of the camera (float64)."""
    X = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    X = X[X[:, 2] > 0.5]
    uvw = X @ K.T
    return uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2], X[:, 2]


# ------------------------------------------------------------------------------------------ layout, readers


def test_pykitti_reads_a_generated_drive(kitti_out):
    data = pykitti.raw(str(kitti_out), DATE, "0001")
    assert len(data) == FRAMES
    assert data.get_cam2(0).size == (1242, 375)
    velo = data.get_velo(0)
    assert velo.ndim == 2 and velo.shape[1] == 4 and velo.dtype == np.float32
    assert len(data.oxts) == FRAMES
    # pykitti keeps only the x offset of P_rect_02; KITTI's y/z offsets are 0.4 mm / 2.7 mm.
    np.testing.assert_allclose(data.calib.T_cam2_velo, kitti_rig().T_cam_velo, atol=3e-3)
    np.testing.assert_allclose(data.calib.K_cam2, kitti_rig().K)


def test_kitti_raw_drive_reads_a_generated_drive(kitti_out):
    kitti = pytest.importorskip("regnet_pl.data.kitti")
    source = kitti.KittiRawDrive(kitti_out, DATE, "0002")
    rig = Drive(DriveSpec(0, 1, FRAMES, "kitti")).rig
    assert len(source) == FRAMES and source.image_size == (375, 1242)
    np.testing.assert_allclose(source.T_cam_velo, rig.T_cam_velo, atol=1e-12)
    np.testing.assert_allclose(source.K, rig.K, atol=1e-12)
    frame = source[FRAMES - 1]
    assert frame.image.shape == (375, 1242, 3) and frame.image.dtype == np.uint8
    np.testing.assert_array_equal(
        frame.points, pykitti.raw(str(kitti_out), DATE, "0002").get_velo(FRAMES - 1)
    )


def test_kitti_rig_calibration_is_the_official_file(kitti_out, kitti_sample_root):
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        assert (kitti_out / DATE / name).read_bytes() == (kitti_sample_root / DATE / name).read_bytes(), name


def test_kitti_rig_mounting_heights():
    drive = Drive(DriveSpec(0, 0, 1, "kitti"))
    T_street_velo, T_street_cam = drive.poses(0)
    assert abs(T_street_velo[2, 3] - 1.73) < 0.02
    assert abs(T_street_cam[2, 3] - 1.65) < 0.02


def test_kitti_rig_T_cam_velo_is_the_devkit_projection():
    cam = {line.split(":")[0]: line.split(":")[1] for line in KITTI_CAM_TO_CAM.splitlines()}
    velo = {line.split(":")[0]: line.split(":")[1] for line in KITTI_VELO_TO_CAM.splitlines()}
    P = np.array(cam["P_rect_02"].split(), float).reshape(3, 4)
    R_rect = np.eye(4)
    R_rect[:3, :3] = np.array(cam["R_rect_00"].split(), float).reshape(3, 3)
    Rt = np.eye(4)
    Rt[:3, :3] = np.array(velo["R"].split(), float).reshape(3, 3)
    Rt[:3, 3] = np.array(velo["T"].split(), float)
    rig = kitti_rig()
    X = np.array([[10.0, 2.0, -1.0, 1.0], [30.0, -5.0, 0.5, 1.0]])
    devkit = (P @ R_rect @ Rt @ X.T).T
    ours = (rig.K @ (rig.T_cam_velo @ X.T)[:3]).T
    np.testing.assert_allclose(ours[:, :2] / ours[:, 2:], devkit[:, :2] / devkit[:, 2:], atol=1e-9)
    assert rig.image_size == (375, 1242)


def test_timestamps_past_midnight_are_the_next_day_regression(tmp_path):
    """Drive 0096 starts at 23:50: from its 6001st frame on its timestamps said "2011-09-26 24:00:00", which
    pykitti (and any strptime) refused."""
    import datetime as dt

    from regnet_pl.data.synthetic.writer import _write_timestamps

    for sub in ("oxts", "image_02", "velodyne_points"):
        (tmp_path / sub).mkdir()
    _write_timestamps(tmp_path, DATE, DriveSpec(0, 95, 6002, "kitti"))
    lines = (tmp_path / "velodyne_points" / "timestamps.txt").read_text().splitlines()
    times = [dt.datetime.strptime(line[:-3], "%Y-%m-%d %H:%M:%S.%f") for line in lines]  # as pykitti reads them
    assert lines[0] == "2011-09-26 23:50:00.000000000" and lines[-1] == "2011-09-27 00:00:00.100000000"
    assert {b - a for a, b in zip(times[:-1], times[1:], strict=True)} == {dt.timedelta(seconds=0.1)}


def test_oxts_follow_the_trajectory(kitti_out):
    data = pykitti.raw(str(kitti_out), DATE, "0001")
    traj = Drive(DriveSpec(0, 0, FRAMES, "kitti")).scene.trajectory
    p = traj.position(np.arange(FRAMES) / 10.0)
    for k, packet in enumerate(data.oxts):
        # pykitti's Mercator poses give back the distance travelled (ENU is the street turned about z).
        assert np.linalg.norm(packet.T_w_imu[:3, 3]) == pytest.approx(np.linalg.norm(p[k] - p[0]), abs=1e-6)
    step = np.linalg.norm(data.oxts[1].T_w_imu[:3, 3] - data.oxts[0].T_w_imu[:3, 3])
    assert data.oxts[0].packet.vf == pytest.approx(step / 0.1, rel=0.05)
    heading = np.arctan2(*(data.oxts[1].T_w_imu[1::-1, 3] - data.oxts[0].T_w_imu[1::-1, 3]))
    assert np.angle(np.exp(1j * (heading - data.oxts[0].packet.yaw))) == pytest.approx(0.0, abs=0.05)
    assert data.oxts[0].packet.az == pytest.approx(9.81, abs=0.5)  # specific force: gravity included
    # Rates and accelerations agree with the change of the poses and velocities between packets.
    a, b = data.oxts[0].packet, data.oxts[1].packet
    assert (b.yaw - a.yaw) / 0.1 == pytest.approx((a.wu + b.wu) / 2, abs=1e-4)
    assert (b.vf - a.vf) / 0.1 == pytest.approx((a.af + b.af) / 2, abs=1e-2)
    assert np.hypot(a.vn, a.ve) == pytest.approx(np.hypot(a.vf, a.vl), rel=1e-6)
    dt = np.diff([t.timestamp() for t in data.timestamps])
    np.testing.assert_allclose(dt, 0.1, atol=1e-6)
    folder = kitti_out / DATE / f"{DATE}_drive_0001_sync"
    oxts_stamps = (folder / "oxts" / "timestamps.txt").read_text()
    for name in (
        "image_02/timestamps.txt",
        "velodyne_points/timestamps.txt",
        "velodyne_points/timestamps_start.txt",
        "velodyne_points/timestamps_end.txt",
    ):
        # regression: KITTI's offsets (camera +0.35 ms, a 100 ms sweep) were written for data rendered at one
        # instant, so a deskewing by them moved the points of a moving car by up to 0.56 m
        assert (folder / name).read_text() == oxts_stamps and len(oxts_stamps.splitlines()) == FRAMES


def test_random_rig_gives_each_drive_its_date_and_rig(random_out):
    rigs = []
    for i, date in enumerate((DATE, "2011_09_27")):
        data = pykitti.raw(str(random_out), date, f"{i + 1:04d}")
        rig = Drive(DriveSpec(1, i, 1, "random")).rig
        # No y/z offsets in the random rigs' P_rect_02: pykitti's T_cam2_velo is exact.
        np.testing.assert_allclose(data.calib.T_cam2_velo, rig.T_cam_velo, atol=1e-9)
        width, height = data.get_cam2(0).size
        assert (height, width) == rig.image_size
        assert 370 <= height <= 400 and 1224 <= width <= 1300 and 650 <= rig.K[0, 0] <= 800
        rigs.append(rig)
    kitti = kitti_rig()
    for rig in rigs:
        delta = np.linalg.inv(kitti.T_cam_velo) @ rig.T_cam_velo  # the LiDAR's move, in its own frame
        angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
        assert 0.1 < angle < 4.0 * np.sqrt(3) + 0.1
        assert 0.005 < np.linalg.norm(delta[:3, 3]) < 0.25 * np.sqrt(3) + 0.01
    assert not np.allclose(rigs[0].T_cam_velo, rigs[1].T_cam_velo)


def test_random_rig_files_match_its_matrices():
    kitti = pytest.importorskip("regnet_pl.data.kitti")
    rig = random_rig(np.random.default_rng(5))
    parsed = {
        k: np.array(v.split(), float)
        for k, v in (line.split(":", 1) for line in rig.cam_to_cam.splitlines()[1:])
    }
    assert {
        f"{key}_0{i}" for key in ("S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect") for i in range(4)
    } <= set(parsed)
    P = parsed["P_rect_02"].reshape(3, 4)
    np.testing.assert_allclose(kitti.camera_offset(P, "test")[:3, 3], [P[0, 3] / P[0, 0], 0, 0], atol=1e-12)


# --------------------------------------------------------------------------------------------- the sensors


def test_scans_have_hdl64_point_counts_ranges_and_reflectance(kitti_out):
    for drive in ("0001", "0002"):
        data = pykitti.raw(str(kitti_out), DATE, drive)
        for k in range(FRAMES):
            points = data.get_velo(k)
            assert 95_000 <= len(points) <= 135_000, len(points)
            r = np.linalg.norm(points[:, :3], axis=1)
            assert np.isfinite(points).all() and r.min() >= 1.9 and r.max() <= MAX_RANGE_M + 0.2
            assert r.max() > 110  # the HDL-64E's 120 m: far facades still return, not cut off nearer
            assert points[:, 3].min() >= 0 and points[:, 3].max() <= 1
            np.testing.assert_allclose(points[:, 3] * 100, np.round(points[:, 3] * 100), atol=1e-3)


def test_scans_have_64_rings_at_the_claimed_elevations(kitti_out):
    points = pykitti.raw(str(kitti_out), DATE, "0001").get_velo(0)
    el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    nearest = np.abs(el[:, None] - BEAM_ELEVATIONS_DEG[None, :])
    assert nearest.min(1).max() < 0.01  # every point lies on one of the 64 claimed cones
    ring = nearest.argmin(1)
    counts = np.bincount(ring, minlength=64)
    assert (counts > 0).all()
    # The lower block sees the ground all around: full 360° sweeps.
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    for b in range(40, 64):
        assert len(np.unique(np.floor(az[ring == b] / 10))) == 36
    assert np.all(np.diff(ring) >= 0)  # stored ring by ring, top beam first, like KITTI's files


def _ring_elevations(points: np.ndarray) -> np.ndarray:
    """Each ring's elevation (degrees, bottom ring first) as its ground returns ahead show it: the median over
    the returns within ±25° of straight ahead on the road (z −1.95 .. −1.45 m), NaN where a ring has none.
    Rings are cut where the azimuth wraps, as KITTI's files are stored ring by ring."""
    az = np.arctan2(points[:, 1], points[:, 0])
    cuts = np.flatnonzero(np.abs(np.diff(az)) > np.pi) + 1
    out = []
    for ring in [r for r in np.split(points, cuts) if len(r) > 200][::-1]:
        m = (np.abs(np.degrees(np.arctan2(ring[:, 1], ring[:, 0]))) < 25) & (ring[:, 2] < -1.45) & (ring[:, 2] > -1.95)
        el = np.degrees(np.arctan2(ring[m, 2], np.hypot(ring[m, 0], ring[m, 1])))
        out.append(np.median(el) if m.sum() > 5 else np.nan)
    return np.array(out)


def test_kitti_sample_lidar_is_hdl64e_kitti_not_the_data_sheet(kitti_sample_root):
    """The regression behind ``hdl64e-kitti``: KITTI's HDL-64E has its lower block at −8.9° .. −23.6°, 1.2°
    shallower at the bottom than the data sheet's −24.8°, which moves the rings on the road by ~25 cm."""
    drive = kitti_sample_root / DATE / f"{DATE}_drive_unknown_sync" / "velodyne_points" / "data"
    measured = np.nanmedian([_ring_elevations(np.fromfile(f, np.float32).reshape(-1, 4)[:, :3])[:32]
                             for f in sorted(drive.glob("*.bin"))[:5]], axis=0)
    assert np.isfinite(measured).all()
    lower = lambda model: np.asarray(model.elevations_deg)[::-1][:32]  # noqa: E731
    ours, sheet = measured - lower(HDL64E_KITTI), measured - lower(HDL64E)
    assert abs(ours[0]) < 0.1 and abs(ours[-1]) < 0.1  # both ends of the lower block
    assert np.sqrt(np.mean(ours**2)) < 0.25  # the lasers between: each has its own offset of ~0.2°
    assert sheet[0] > 1.0 and np.sqrt(np.mean(sheet**2)) > 0.6


@pytest.mark.parametrize("model", [HDL64E, HDL64E_KITTI], ids=lambda m: m.name)
def test_other_lidar_same_street_and_images_rings_on_its_cones(kitti_out, tmp_path, model):
    generate(tmp_path, drives=1, frames=FRAMES, seed=0, lidar=model.name, progress=False)
    rel = f"{DATE}/{DATE}_drive_0001_sync"
    png = "image_02/data/0000000000.png"
    assert (tmp_path / rel / png).read_bytes() == (kitti_out / rel / png).read_bytes()
    points = pykitti.raw(str(tmp_path), DATE, "0001").get_velo(0)
    el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    nearest = np.abs(el[:, None] - np.asarray(model.elevations_deg)[None, :])
    assert nearest.min(1).max() < 0.01
    assert np.bincount(nearest.argmin(1), minlength=64).min() > 0
    manifest = json.loads((tmp_path / rel / MANIFEST).read_text())
    assert manifest["lidar"] == model.record()
    # the measurement of the KITTI sample's test, on a drive whose layout is known
    np.testing.assert_allclose(_ring_elevations(points[:, :3])[:24], np.asarray(model.elevations_deg)[::-1][:24],
                               atol=0.01)


def test_random_lidar_one_layout_per_drive_reproducible_and_in_range(tmp_path):
    layouts = [Drive(DriveSpec(3, i, 1, "kitti", "random")).lidar for i in range(20)]
    assert layouts[0] == Drive(DriveSpec(3, 0, 1, "kitti", "random")).lidar
    assert len({m.elevations_deg for m in layouts}) == 20
    for m in layouts:
        el = np.asarray(m.elevations_deg)
        assert m.beams == 64 and (np.diff(el) < 0).all()
        assert RANDOM_TOP_DEG[0] - 0.2 < el[0] < RANDOM_TOP_DEG[1] + 0.2
        assert RANDOM_BOTTOM_DEG[0] - 0.2 < el[-1] < RANDOM_BOTTOM_DEG[1] + 0.2
    # the named sensors lie inside the random family, so it covers them
    for m in (HDL64E, HDL64E_KITTI):
        el = np.asarray(m.elevations_deg)
        assert RANDOM_TOP_DEG[0] <= el[0] <= RANDOM_TOP_DEG[1]
        assert RANDOM_BOTTOM_DEG[0] <= el[-1] <= RANDOM_BOTTOM_DEG[1]
        gap = el[31] - el[32]
        assert RANDOM_SPLIT_DEG[0] <= el[31] <= RANDOM_SPLIT_DEG[1] and RANDOM_GAP_DEG[0] <= gap <= RANDOM_GAP_DEG[1]
    # the LiDAR has its own random stream: the street, the rig and the camera do not change with it
    a, b = Drive(DriveSpec(3, 0, 1, "random", "random")), Drive(DriveSpec(3, 0, 1, "random", "hdl64e"))
    np.testing.assert_array_equal(a.rig.T_cam_velo, b.rig.T_cam_velo)
    np.testing.assert_array_equal(a.scene.boxes.center, b.scene.boxes.center)


def test_a_layout_of_ones_own_from_yaml(tmp_path, monkeypatch):
    layout = tmp_path / "vlp16.yaml"
    layout.write_text("elevations_deg: [15, 13, 11, 9, 7, 5, 3, 1, -1, -3, -5, -7, -9, -11, -13, -15]\n"
                      "azimuth_steps: 1792\n")
    generate(tmp_path / "o", drives=1, frames=1, seed=0, lidar=str(layout), progress=False)
    points = pykitti.raw(str(tmp_path / "o"), DATE, "0001").get_velo(0)
    el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    ring = np.abs(el[:, None] - np.arange(15, -16, -2)[None, :])
    assert ring.min(1).max() < 0.01 and len(points) < 16 * 1792
    # the same layout by another path is the same drive; another layout under the same name is refused
    monkeypatch.chdir(tmp_path)
    assert generate(tmp_path / "o", drives=1, frames=1, seed=0, lidar="vlp16.yaml", progress=False)
    layout.write_text("elevations_deg: [15, 13, 11, 9, 7, 5, 3, 1, -1, -3, -5, -7, -9, -11, -13, -16]\n"
                      "azimuth_steps: 1792\n")
    with pytest.raises(ValueError, match="with other elevations"):
        generate(tmp_path / "o", drives=1, frames=1, seed=0, lidar=str(layout), progress=False)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (None, "cannot read"),
        ("- 1\n- 2\n", "a mapping with elevations_deg"),
        ("elevations_deg: [1, -1]\nbeams: 2\n", "unknown key"),
        ("elevations_deg: [1, 2, -1]\n", "strictly descending"),
        ("elevations_deg: [1, nope]\n", "list of numbers"),
        ("elevations_deg: [1]\n", "2..256"),
        ("elevations_deg: [90, 1]\n", "within"),
        ("elevations_deg: [1, -1]\nazimuth_steps: 1000\n", "multiple of 32"),
    ],
)
def test_bad_lidar_layout_files_name_the_file_and_the_problem(tmp_path, text, message):
    layout = tmp_path / "mine.yaml"
    if text is not None:
        layout.write_text(text)
    with pytest.raises(ValueError, match=message) as err:
        generate(tmp_path / "o", drives=1, frames=1, seed=0, lidar=str(layout), progress=False)
    assert "mine.yaml" in str(err.value)
    assert not (tmp_path / "o").exists()


def test_regression_a_manifest_that_is_not_a_mapping_or_says_complete_yes(kitti_out, tmp_path):
    """`[]` as the manifest ended in AttributeError; `"complete": "yes"` was skipped as complete here while the
    loader refused the drive and told the user to run this same command again."""
    out = tmp_path / "o"
    shutil.copytree(kitti_out, out)
    manifest = out / DATE / f"{DATE}_drive_0001_sync" / MANIFEST
    record = json.loads(manifest.read_text())
    for text in ("[]", json.dumps({**record, "complete": "yes"})):
        manifest.write_text(text)
        with pytest.raises(ValueError, match=rf"{manifest}: not a manifest of `regnet synth` \(a mapping with "
                                             r"complete: true or false\); delete the drive folder"):
            generate(out, drives=2, frames=FRAMES, seed=0, progress=False)


def test_manifests_from_before_the_lidar_option_are_hdl64e(kitti_out, tmp_path):
    old = tmp_path / "old"
    generate(old, drives=1, frames=1, seed=0, progress=False)
    manifest = old / DATE / f"{DATE}_drive_0001_sync" / MANIFEST
    record = json.loads(manifest.read_text())
    del record["lidar"], record["traffic"]
    manifest.write_text(json.dumps(record))
    assert generate(old, drives=1, frames=1, seed=0, progress=False)  # skipped as complete, not refused
    assert "lidar" not in json.loads(manifest.read_text())
    with pytest.raises(ValueError, match=r"traffic='light' \(asked 'heavy'\)"):
        generate(old, drives=1, frames=1, seed=0, traffic="heavy", progress=False)
    with pytest.raises(ValueError, match=r"lidar='hdl64e' \(asked 'random'\)"):
        generate(old, drives=1, frames=1, seed=0, lidar="random", progress=False)


def _vehicle_bodies(boxes: Primitives) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N×3 centres, N×3 half extents, N yaws) of the vehicles' lowest body boxes: one per car, lorry or bus."""
    body = (boxes.mat == Mat.CAR_BODY) & (boxes.center[:, 2] - boxes.size[:, 2] < 0.5)
    return boxes.center[body], boxes.size[body], boxes.yaw[body]


def _footprints_overlap(c: np.ndarray, h: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """N×N: do the turned rectangles (centre x, y; half extents; yaw) overlap? Separating-axis test, float64."""
    axes = np.stack([np.stack([np.cos(yaw), np.sin(yaw)], 1), np.stack([-np.sin(yaw), np.cos(yaw)], 1)], 1)  # N×2×2
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], float)
    pts = c[:, None, :2] + np.einsum("kj,nj,nja->nka", corners, h[:, :2], axes)  # N×4×2
    separated = np.zeros((len(c), len(c)), bool)
    for owner in range(2):  # the axes of either rectangle of a pair
        for a in range(2):
            ax = axes[:, a]  # N×2
            proj = np.einsum("mka,na->nmk", pts, ax)  # projections of every rectangle m on the axis of n
            lo, hi = proj.min(2), proj.max(2)
            gap = (lo > np.diagonal(hi)[:, None]) | (hi < np.diagonal(lo)[:, None])
            separated |= gap if owner == 0 else gap.T
    return ~separated


@pytest.mark.parametrize("seed", range(12))
def test_heavy_traffic_has_lorries_close_by_a_vehicle_ahead_and_no_overlaps(seed):
    duration = 4.0
    heavy = build_scene(np.random.default_rng(seed), duration, "heavy")
    light = build_scene(np.random.default_rng(seed), duration)
    top = lambda b: (b.center[:, 2] + b.size[:, 2])[np.isin(b.mat, [Mat.CAR_BODY, Mat.CAR_CABIN])]  # noqa: E731
    assert top(light.boxes).max() < 2.1 and top(heavy.boxes).max() > 2.85  # lorries and buses only when heavy
    for t in np.arange(0.0, duration + 1e-9, 0.1):
        c, h, yaw = _vehicle_bodies(heavy.boxes.at(t))
        overlap = _footprints_overlap(c, h, yaw)
        np.fill_diagonal(overlap, False)
        assert not overlap.any(), f"t={t:.1f} s: vehicles at {c[np.nonzero(overlap)[0], :2].round(1).tolist()} overlap"
        # the vehicle ahead in the ego lane: its rear 7-23 m ahead of the IMU at every time
        ego = heavy.trajectory.position(np.array([t]))[0]
        lane = (np.abs(c[:, 1] - heavy.trajectory.lane_y) < 0.2) & (c[:, 0] > ego[0])
        rear = (c[lane, 0] - h[lane, 0]).min() - ego[0]
        assert 7.0 - 1e-6 <= rear <= 23.0 + 4 * heavy.trajectory.speed_amp / heavy.trajectory.speed_w
    # parked lorries stand clear of the tree crowns (which start at 2.3 m)
    lorry = (heavy.boxes.mat == Mat.CAR_BODY) & (heavy.boxes.center[:, 2] - heavy.boxes.size[:, 2] > 1.0)
    parked = lorry & (np.abs(heavy.boxes.velocity).sum(1) == 0)
    crowns = heavy.spheroids.mat == Mat.CROWN
    for i in np.flatnonzero(parked):
        cx, cy = heavy.boxes.center[i, :2]
        hx, hy = heavy.boxes.size[i, :2]
        near = crowns & (np.abs(heavy.spheroids.center[:, 0] - cx) < hx + heavy.spheroids.size[:, 0])
        near &= np.abs(heavy.spheroids.center[:, 1] - cy) < hy + heavy.spheroids.size[:, 1]
        assert not near.any()


def test_footprint_overlap_oracle():
    c = np.array([[0.0, 0, 0], [4.1, 0, 0], [0, 2.1, 0], [3.0, 3.0, 0]])
    h = np.array([[2.0, 1.0, 1], [2.0, 1.0, 1], [2.0, 1.0, 1], [2.0, 0.2, 1]])
    yaw = np.array([0.0, 0.0, 0.0, np.pi / 4])
    got = _footprints_overlap(c, h, yaw)
    assert not got[0, 1] and not got[0, 2] and got[0, 0]
    # turned 45°, the thin box at (3, 3) reaches (1.7, 1.7)..: it misses box 0 (x ≤ 2, y ≤ 1) but cuts box 2
    assert not got[0, 3] and got[2, 3] and got[3, 2]


def test_traffic_is_recorded_and_light_is_the_default(kitti_out, tmp_path):
    manifest = kitti_out / DATE / f"{DATE}_drive_0001_sync" / MANIFEST
    assert json.loads(manifest.read_text())["traffic"] == "light"
    generate(tmp_path, drives=1, frames=1, seed=0, traffic="heavy", progress=False)
    folder = tmp_path / DATE / f"{DATE}_drive_0001_sync"
    assert json.loads((folder / MANIFEST).read_text())["traffic"] == "heavy"
    with pytest.raises(ValueError, match=r"traffic='heavy' \(asked 'light'\)"):
        generate(tmp_path, drives=1, frames=1, seed=0, progress=False)


def _check_lidar_matches_camera(data: pykitti.raw, drive: Drive, k: int) -> None:
    depth, mat = drive.depth(k)
    height, width = drive.rig.image_size
    u, v, z = _project(data.get_velo(k), drive.rig.K, drive.rig.T_cam_velo)
    inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    ui, vi, z = np.round(u[inside]).astype(int), np.round(v[inside]).astype(int), z[inside]
    assert len(z) > 8_000
    seen = depth[vi, ui]
    # No LiDAR return where the camera sees sky (a few at silhouettes, from the sensors' parallax).
    assert np.isinf(seen).mean() < 0.003
    agree = np.abs(seen - z) < np.maximum(0.1, 0.02 * z)
    assert agree.mean() > 0.95
    car = np.isin(mat[vi, ui], [Mat.CAR_BODY, Mat.CAR_CABIN, Mat.WHEEL])
    assert car.sum() > 100 and agree[car].mean() > 0.9


def test_lidar_sees_what_the_camera_sees(kitti_out):
    data = pykitti.raw(str(kitti_out), DATE, "0001")
    drive = Drive(DriveSpec(0, 0, FRAMES, "kitti"))
    for k in range(FRAMES):
        _check_lidar_matches_camera(data, drive, k)


def test_lidar_sees_what_the_camera_sees_on_random_rigs(random_out):
    for i, date in enumerate((DATE, "2011_09_27")):
        _check_lidar_matches_camera(
            pykitti.raw(str(random_out), date, f"{i + 1:04d}"), Drive(DriveSpec(1, i, 1, "random")), 0
        )


def test_images_look_like_a_street(kitti_out):
    data = pykitti.raw(str(kitti_out), DATE, "0001")
    drive = Drive(DriveSpec(0, 0, FRAMES, "kitti"))
    image = np.asarray(data.get_cam2(0)).astype(float)
    depth, mat = drive.depth(0)
    sky, road = image[mat == Mat.SKY], image[mat == Mat.ROAD]
    assert len(sky) > 1000 and len(road) > 50_000
    assert sky.mean() > road.mean()  # bright sky over dark asphalt
    assert np.abs(road - road.mean(1, keepdims=True)).mean() < 8  # asphalt is grey
    # Edges without depth edges (lane markings, windows, tiles): strong image gradients where the
    # depth is smooth, as well as at the depth discontinuities.
    grey = cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(float)
    grad = np.hypot(cv2.Sobel(grey, cv2.CV_64F, 1, 0), cv2.Sobel(grey, cv2.CV_64F, 0, 1))
    logd = np.log(np.minimum(depth, 1e3))
    smooth = np.hypot(*np.gradient(logd)) < 0.02
    assert (grad[smooth] > 150).sum() > 2000
    noise = image[mat == Mat.ROAD] - cv2.GaussianBlur(image, (0, 0), 3)[mat == Mat.ROAD]
    assert 0.5 < noise.std() < 15  # a little sensor noise and texture, not a flat fill


def _edge_score(image: np.ndarray, points: np.ndarray, K: np.ndarray, T: np.ndarray) -> float:
    """Mean image gradient at LiDAR depth discontinuities (Levinson & Thrun's alignment cue)."""
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 1.5)
    grad = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    r = np.linalg.norm(points[:, :3], axis=1)
    jump = np.zeros(len(r), bool)
    jump[1:] |= r[:-1] - r[1:] > 0.8  # nearer than its predecessor on the ring: a foreground edge
    jump[:-1] |= r[1:] - r[:-1] > 0.8
    u, v, _ = _project(points[jump], K, T)
    inside = (u >= 0) & (u < image.shape[1] - 1) & (v >= 0) & (v < image.shape[0] - 1)
    return float(grad[np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)].mean())


def _decalibrations(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """φ with a 1° rotation about a random axis and a 5 cm translation in a random direction."""
    out = []
    for _ in range(n):
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        axis, shift = axis / np.linalg.norm(axis), shift / np.linalg.norm(shift)
        R, _ = cv2.Rodrigues(axis * np.radians(1.0))
        phi = np.eye(4)
        phi[:3, :3], phi[:3, 3] = R, 0.05 * shift
        out.append(phi)
    return out


def _scores(kitti_out: Path, score) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    true, off = [], []
    for drive in ("0001", "0002"):
        data = pykitti.raw(str(kitti_out), DATE, drive)
        rig = Drive(DriveSpec(0, int(drive) - 1, FRAMES, "kitti")).rig
        for k in range(FRAMES):
            image, points = np.asarray(data.get_cam2(k)), data.get_velo(k)
            true.append(float(score(image, points, rig.K, rig.T_cam_velo)))
            off.append(
                [float(score(image, points, rig.K, rig.T_cam_velo @ phi)) for phi in _decalibrations(rng, 4)]
            )
    return np.array(true), np.array(off)


def test_depth_edges_align_with_image_edges_only_at_the_true_calibration(kitti_out):
    true, off = _scores(kitti_out, _edge_score)
    assert (true[:, None] > off).mean() > 0.9
    assert true.mean() > 1.15 * off.mean()


def test_the_same_edge_cue_separates_calibrations_on_the_real_sample(kitti_sample_root):
    """The reference for the test above: real KITTI frames show the property the synthetic ones must have."""
    kitti = pytest.importorskip("regnet_pl.data.kitti")
    source = kitti.KittiRawDrive(kitti_sample_root, DATE, "unknown")
    rng = np.random.default_rng(0)
    true, off = [], []
    for k in range(0, len(source), 2):
        f = source[k]
        true.append(_edge_score(f.image, f.points, f.K, f.T_cam_velo))
        off.append(
            [_edge_score(f.image, f.points, f.K, f.T_cam_velo @ phi) for phi in _decalibrations(rng, 4)]
        )
    true, off = np.array(true), np.array(off)
    assert (true[:, None] > off).mean() > 0.85
    assert true.mean() > 1.1 * off.mean()


def test_alignment_score_prefers_the_true_calibration(kitti_out):
    alignment = pytest.importorskip("regnet_pl.alignment")
    true, off = _scores(kitti_out, alignment.alignment_score)
    assert (true[:, None] > off).mean() > 0.85
    assert true.mean() > off.mean()


# ------------------------------------------------------------------------------------ ray casting oracles


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _box_oracle(d: np.ndarray, c: np.ndarray, h: np.ndarray, yaw: float) -> np.ndarray:
    """float64 slab test from the origin, rays d (n×3)."""
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    o, dl = R.T @ -c, d @ R
    t1, t2 = (-h - o) / dl, (h - o) / dl
    tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    return np.where((tn <= tf) & (tn > 0), tn, np.inf)


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _cylinder_oracle(d, c, r, height):
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = -2 * (c[0] * d[:, 0] + c[1] * d[:, 1])
    cc = c[0] ** 2 + c[1] ** 2 - r * r
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(disc)) / (2 * a)
    z = t * d[:, 2]
    side = np.where((disc >= 0) & (t > 0) & (z >= c[2]) & (z <= c[2] + height), t, np.inf)
    tc = (c[2] + height) / d[:, 2]
    q = tc[:, None] * d[:, :2] - c[:2]
    cap = np.where((tc > 0) & ((q**2).sum(1) <= r * r), tc, np.inf)
    return np.minimum(side, cap)


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _spheroid_oracle(d, c, rh, rv):
    s = np.array([1 / rh, 1 / rh, 1 / rv])
    ds, cs = d * s, c * s
    a, b, cc = (ds**2).sum(1), -2 * ds @ cs, (cs**2).sum() - 1
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _one(center, size, yaw=0.0) -> Primitives:
    z = np.zeros((1, 3))
    return Primitives(
        np.array([center], float),
        np.array([size], float),
        np.array([yaw]),
        np.zeros((1, 2)),
        np.array([int(Mat.BUILDING)]),
        z,
        np.zeros((1, 4)),
    )


def _small_camera(pitch: float, yaw: float):
    K = np.array([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]])
    size = (60, 80)
    # camera (x right, y down, z forward) looking along street x, turned by yaw and pitched.
    base = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # street → camera
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    R_street_cam = Rz @ Ry @ base.T
    u, v = np.meshgrid(np.arange(size[1]), np.arange(size[0]))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    return K, size, R_street_cam, d_cam @ R_street_cam.T


def _full_bounds(rows: int, cols: int):
    def bounds(center, half, yaw):
        n = len(center)
        return np.zeros(n, int), np.full(n, rows), np.zeros(n, int), np.full(n, cols)

    return bounds


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from([BOX, CYLINDER, SPHEROID]),
    center=st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-3, 6)),
    size=st.tuples(st.floats(0.1, 8), st.floats(0.1, 8), st.floats(0.1, 8)),
    yaw=st.floats(-3.2, 3.2),
    pitch=st.floats(-0.3, 0.3),
    cam_yaw=st.floats(-3.2, 3.2),
)
def test_camera_cast_matches_float64_oracle_and_culling_loses_nothing(
    kind, center, size, yaw, pitch, cam_yaw
):
    K, shape, R_street_cam, dirs = _small_camera(pitch, cam_yaw)
    origin = np.array([0.0, 0.0, 10.0])  # ground far below: the object decides
    if kind == CYLINDER:
        size = (size[0], size[0], size[2])
    if kind == SPHEROID:
        size = (size[0], size[0], size[2])
    c = np.array(center) + origin * [0, 0, 1]
    rel = c - origin
    # The camera outside the object, 10 cm off its surfaces and their planes: no ray runs along a face,
    # where float32 and float64 may rightly disagree.
    if kind == BOX:
        cy_, sy_ = np.cos(yaw), np.sin(yaw)
        o_local = np.abs([cy_ * rel[0] + sy_ * rel[1], -sy_ * rel[0] + cy_ * rel[1], rel[2]])
        assume(np.all(np.abs(o_local - np.array(size)) > 0.1) and np.any(o_local > np.array(size)))
    elif kind == CYLINDER:
        assume(abs(np.hypot(rel[0], rel[1]) - size[0]) > 0.1 and abs(rel[2]) > 0.1)
        assume(abs(rel[2] + size[2]) > 0.1 and np.hypot(rel[0], rel[1]) > size[0])
        # nor a pixel column tangent to the side (radius 1 at y = 1 before a level camera, a case hypothesis found):
        # float32 misses the whole column of rays that float64 grazes
        d = dirs.reshape(-1, 3)
        axis = np.abs(d[:, 0] * rel[1] - d[:, 1] * rel[0]) / np.hypot(d[:, 0], d[:, 1])
        assume((np.abs(axis - size[0]) < 1e-5).mean() < 1e-3)
    else:
        assume(np.sum((rel / (np.array(size) + 0.1)) ** 2) > 1.0)
    prim = _one(c, size, yaw if kind == BOX else 0.0)
    grid = RayGrid.from_dirs(dirs.astype(np.float32), (16, 16))
    culled = cast(grid, pinhole_bounds(K, R_street_cam.T, shape), {kind: prim}, origin, 500.0)
    full = cast(grid, _full_bounds(*shape), {kind: prim}, origin, 500.0)
    t_culled, t_full = grid.untile(culled.t), grid.untile(full.t)
    np.testing.assert_array_equal(t_culled, t_full)  # culling never drops a hit
    d = dirs.reshape(-1, 3)
    if kind == BOX:
        oracle = _box_oracle(d, rel, np.array(size), yaw)
    elif kind == CYLINDER:
        oracle = _cylinder_oracle(d, rel, size[0], size[2])
    else:
        oracle = _spheroid_oracle(d, rel, size[0], size[2])
    with np.errstate(divide="ignore", over="ignore"):
        ground = np.where(d[:, 2] < 0, -origin[2] / d[:, 2], np.inf)
    oracle = np.minimum(oracle, ground).reshape(shape)
    # Near-horizontal rays meet the ground beyond 10 km, where float32 and float64 differ: the horizon.
    far = 1e4
    oracle, t_full = np.where(oracle > far, np.inf, oracle), np.where(t_full > far, np.inf, t_full)
    close = np.isclose(t_full, oracle, rtol=1e-4, atol=1e-4) | (np.isinf(t_full) & np.isinf(oracle))
    assert close.mean() > 0.995


@settings(max_examples=40, deadline=None)
@given(
    center=st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-4, 6)),
    size=st.tuples(st.floats(0.1, 10), st.floats(0.1, 10), st.floats(0.1, 6)),
    yaw=st.floats(-3.2, 3.2),
    tilt=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-3.2, 3.2)),
)
def test_lidar_culling_loses_nothing(center, size, yaw, tilt):
    roll, pitch, heading = tilt
    R = cv2.Rodrigues(np.array([roll, pitch, 0.0]))[0] @ cv2.Rodrigues(np.array([0, 0, heading]))[0]
    elev = np.radians(np.linspace(-24.8, 2.0, 16))
    n_az = 256
    az = -np.pi + (np.arange(n_az) + 0.3) * 2 * np.pi / n_az
    d_velo = np.stack(
        [
            np.cos(elev)[:, None] * np.cos(az),
            np.cos(elev)[:, None] * np.sin(az),
            np.broadcast_to(np.sin(elev)[:, None], (16, n_az)),
        ],
        -1,
    )
    grid = RayGrid.from_dirs((d_velo @ R.T).astype(np.float32), (8, 32), wrap=True)
    origin = np.array([0.0, 0.0, 1.73])
    prim = _one(np.array(center) + [0, 0, 1.73], size, yaw)
    culled = cast(grid, spherical_bounds(R.T, elev, -np.pi, n_az), {BOX: prim}, origin, 500.0)
    full = cast(grid, _full_bounds(16, n_az), {BOX: prim}, origin, 500.0)
    np.testing.assert_array_equal(grid.untile(culled.t), grid.untile(full.t))


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _shadow_oracle(
    points: np.ndarray, s: np.ndarray, kind: int, c: np.ndarray, size, yaw: float
) -> np.ndarray:
    """float64: does the ray from each point (n×3) towards the sun s meet the primitive?"""
    q = points - c
    if kind == BOX:
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        o, d = q @ R, s @ R
        t1, t2 = (-np.array(size) - o) / d, (np.array(size) - o) / d
        tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        return (tn <= tf) & (tf > 0)
    if kind == CYLINDER:
        r, height = size[0], size[2]
        a, b = s[0] ** 2 + s[1] ** 2, q[:, 0] * s[0] + q[:, 1] * s[1]
        disc = b * b - a * (q[:, 0] ** 2 + q[:, 1] ** 2 - r * r)
        t1, t2 = (-b - np.sqrt(disc)) / a, (-b + np.sqrt(disc)) / a
        return (disc >= 0) & (t2 > 0) & (q[:, 2] + t2 * s[2] >= 0) & (q[:, 2] + t1 * s[2] <= height)
    k = np.array([1 / size[0], 1 / size[0], 1 / size[2]])
    qs, ds = q * k, s * k
    a, b, cc = ds @ ds, qs @ ds, (qs**2).sum(1) - 1
    return (b * b - a * cc >= 0) & (-b + np.sqrt(b * b - a * cc) > 0)


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from([BOX, CYLINDER, SPHEROID]),
    center=st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0.5, 8)),
    size=st.tuples(st.floats(0.2, 8), st.floats(0.2, 8), st.floats(0.2, 8)),
    yaw=st.floats(-3.2, 3.2),
    sun=st.tuples(st.floats(-3.2, 3.2), st.floats(0.15, 1.4)),
    seed=st.integers(0, 2**16),
)
def test_shadows_match_float64_shadow_rays(kind, center, size, yaw, sun, seed):
    shadows = pytest.importorskip("regnet_pl.data.synthetic.shadows")
    if kind != BOX:
        size, yaw = (size[0], size[0], size[2]), 0.0
    az, el = sun
    s = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    points = np.random.default_rng(seed).uniform([-40, -40, 0], [40, 40, 4], (2000, 3))
    c = np.array(center)
    prim = _one(c, size, yaw)
    prim.mat[:] = int(Mat.CAR_BODY)
    got = shadows.in_shadow(points.T.astype(np.float32), s, {kind: prim})
    want = _shadow_oracle(points, s, kind, c, size, yaw)
    # Near-tangent rays may flip in float32.
    assert (got == want).mean() > 0.995


# ------------------------------------------------------------------------------- determinism, atomic writes


def test_same_seed_gives_identical_bytes_other_seed_differs(kitti_out, tmp_path):
    again = tmp_path / "again"
    generate(again, drives=1, frames=FRAMES, seed=0, progress=False)
    ours = _tree_digest(again)
    theirs = {k: v for k, v in _tree_digest(kitti_out).items() if "drive_0002" not in k}
    assert ours == theirs
    other = tmp_path / "other"
    generate(other, drives=1, frames=1, seed=1, progress=False)
    for sub in ("image_02/data/0000000000.png", "velodyne_points/data/0000000000.bin"):
        rel = f"{DATE}/{DATE}_drive_0001_sync/{sub}"
        assert (other / rel).read_bytes() != (kitti_out / rel).read_bytes()


class _Stop(Exception):
    pass


@pytest.mark.parametrize("workers", [1, 2])
def test_a_drive_is_finished_as_soon_as_its_frames_are_written_regression(kitti_out, tmp_path, workers):
    """An interrupted run left a fully rendered drive "complete": false, without timestamps, until every drive was
    done: readers refused it."""
    out = tmp_path / "w"
    written = []

    def stop_in_the_second_drive() -> None:
        written.append(1)
        if len(written) == FRAMES + 1:
            raise _Stop

    with pytest.raises(_Stop):
        generate(out, drives=2, frames=FRAMES, seed=0, progress=False, on_frame=stop_in_the_second_drive,
                 workers=workers)
    # with two workers either drive may be the one written first
    complete = [n for n in ("0001", "0002")
                if json.loads((out / DATE / f"{DATE}_drive_{n}_sync" / MANIFEST).read_text())["complete"]]
    assert len(complete) == 1 and len(pykitti.raw(str(out), DATE, complete[0]).timestamps) == FRAMES
    generate(out, drives=2, frames=FRAMES, seed=0, progress=False, workers=workers)
    assert _tree_digest(out) == _tree_digest(kitti_out)  # resumed to the same bytes


def test_an_interrupted_run_leaves_no_whole_looking_drive_and_resumes(kitti_out, tmp_path):
    out = tmp_path / "interrupted"
    written = []

    def stop_after_one() -> None:
        written.append(1)
        if len(written) == 1:
            raise _Stop

    with pytest.raises(_Stop):
        generate(out, drives=1, frames=FRAMES, seed=0, progress=False, on_frame=stop_after_one)
    folder = out / DATE / f"{DATE}_drive_0001_sync"
    assert not list(out.rglob(".*.tmp-*"))
    assert [p.name for p in (folder / "image_02" / "data").iterdir()] == ["0000000000.png"]
    assert json.loads((folder / MANIFEST).read_text())["complete"] is False
    with pytest.raises(FileNotFoundError):  # no timestamps yet: readers refuse the drive
        pykitti.raw(str(out), DATE, "0001")
    # A run killed mid-write leaves only a hidden temporary, which no reader lists and the resume removes.
    (folder / "image_02" / "data" / ".0000000001.png.tmp-999").write_bytes(b"\x89PNG half")
    generate(out, drives=1, frames=FRAMES, seed=0, progress=False)
    assert not list(out.rglob(".*.tmp-*"))
    assert _tree_digest(out) == {k: v for k, v in _tree_digest(kitti_out).items() if "drive_0002" not in k}


def test_rerun_skips_complete_drives_and_refuses_other_ones(kitti_out):
    png = kitti_out / DATE / f"{DATE}_drive_0001_sync" / "image_02" / "data" / "0000000000.png"
    before = png.stat().st_mtime_ns
    folders = generate(kitti_out, drives=2, frames=FRAMES, seed=0, progress=False)
    assert png.stat().st_mtime_ns == before
    assert [f.name for f in folders] == [f"{DATE}_drive_0001_sync", f"{DATE}_drive_0002_sync"]
    with pytest.raises(ValueError, match="seed=0"):
        generate(kitti_out, drives=1, frames=FRAMES, seed=7, progress=False)
    with pytest.raises(ValueError, match="frames"):
        generate(kitti_out, drives=1, frames=FRAMES + 1, seed=0, progress=False)


def test_rerun_over_complete_drives_says_so_in_one_line_not_one_per_drive(kitti_out, capsys):
    generate(kitti_out, drives=2, frames=FRAMES, seed=0, progress=True)
    printed = "".join(capsys.readouterr())
    assert f"2 of 2 drives ({DATE}) already complete, skipped" in printed
    assert "drive_0001_sync" not in printed
    assert "%|" not in printed  # regression: and a progress bar jumping from 0 to 100 % at millions of frames/s


def test_refuses_foreign_folders_and_other_calibrations(tmp_path):
    foreign = tmp_path / "a" / DATE / f"{DATE}_drive_0001_sync" / "image_02"
    foreign.mkdir(parents=True)
    (foreign / "x.png").write_bytes(b"")
    with pytest.raises(ValueError, match="not written by"):
        generate(tmp_path / "a", drives=1, frames=1, seed=0, progress=False)
    # Every drive is checked before anything is written: drive 0002 in the way → no drive 0001 either.
    foreign.rename(foreign.parent.parent / "stash")
    second = tmp_path / "a" / DATE / f"{DATE}_drive_0002_sync"
    second.mkdir()
    (second / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="drive_0002_sync.*not written by"):
        generate(tmp_path / "a", drives=2, frames=1, seed=0, progress=False)
    assert not (tmp_path / "a" / DATE / f"{DATE}_drive_0001_sync" / MANIFEST).exists()
    (tmp_path / "b" / DATE).mkdir(parents=True)
    (tmp_path / "b" / DATE / "calib_velo_to_cam.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    with pytest.raises(ValueError, match="different calibration"):
        generate(tmp_path / "b", drives=1, frames=1, seed=0, progress=False)


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"frames": 0}, "frames"),
        ({"drives": -1}, "drives"),
        ({"seed": -3}, "seed"),
        ({"date": "2011-09-26"}, "date"),
        ({"rig": "velodyne"}, "rig"),
        ({"workers": 0}, "workers"),
        ({"lidar": "vlp16"}, "lidar"),
        ({"traffic": "jam"}, "traffic"),
        ({"lidar": 5}, "lidar"),
        # regression: an OverflowError traceback (each random-rig drive takes the next day)
        ({"date": "9999_12_31", "rig": "random", "drives": 2}, "date: 9999_12_31 leaves no room for 2 days"),
    ],
)
def test_bad_arguments_name_the_key(tmp_path, kwargs, key):
    args = {"drives": 1, "frames": 1, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=key):
        generate(tmp_path, progress=False, **args)
    assert not any(tmp_path.iterdir())


def test_cli(tmp_path, capsys):
    assert (
        synth_main(
            ["--out", str(tmp_path / "o"), "--preset", "tiny", "--drives", "1", "--frames", "1", "--quiet"]
        )
        == 0
    )
    assert "1 drive(s)" in capsys.readouterr().out
    assert (tmp_path / "o" / DATE / f"{DATE}_drive_0001_sync" / "oxts" / "timestamps.txt").is_file()
    assert synth_main(["--out", str(tmp_path / "p"), "--frames", "0", "--quiet"]) == 2
    assert "frames" in capsys.readouterr().err
    assert synth_main(["--out", str(tmp_path / "p"), "--preset", "nope", "--quiet"]) == 2
    assert "tiny" in capsys.readouterr().err  # lists the known presets
    bad = tmp_path / "bad.yaml"
    bad.write_text("drives: 1\nframez: 3\n")
    assert synth_main(["--out", str(tmp_path / "p"), "--preset", str(bad), "--quiet"]) == 2
    assert "framez" in capsys.readouterr().err
    assert synth_main(["--out", str(tmp_path / "q"), "--preset", "tiny", "--drives", "1", "--frames", "1",
                       "--lidar", "hdl64e-kitti", "--quiet"]) == 0
    manifest = tmp_path / "q" / DATE / f"{DATE}_drive_0001_sync" / MANIFEST
    assert json.loads(manifest.read_text())["lidar"]["name"] == "hdl64e-kitti"
    assert synth_main(["--out", str(tmp_path / "r"), "--lidar", "vlp16", "--quiet"]) == 2
    assert "hdl64e-kitti" in capsys.readouterr().err
    bad.write_text("traffic: 3\n")
    assert synth_main(["--out", str(tmp_path / "p"), "--preset", str(bad), "--quiet"]) == 2
    assert "traffic" in capsys.readouterr().err


def _session_processes(sid: int) -> list[int]:
    """The live (not zombie) processes of session ``sid`` (Linux /proc)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.slow  # a run and its two spawned workers
@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the processes from /proc")
def test_workers_end_when_their_run_is_killed_regression(tmp_path):
    """A `--workers 2` run killed by SIGKILL (the OOM killer) or SIGTERM left its two workers waiting for work
    forever, 350 MB each, holding the run's stdout: a script reading it never saw the end."""
    import signal
    import subprocess
    import sys
    import time

    script = ("import sys; from regnet_pl.data.synthetic import generate; "
              "generate(sys.argv[1], drives=1, frames=40, seed=0, workers=2, progress=False)")
    out = tmp_path / "out"
    run = subprocess.Popen([sys.executable, "-c", script, str(out)], start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not list(out.rglob("*.bin")):  # the workers are past their start
            assert run.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        assert len(_session_processes(run.pid)) >= 3  # the run, its two workers (and the resource tracker)
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=30)
        deadline = time.monotonic() + 20
        while _session_processes(run.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _session_processes(run.pid) == []
    finally:
        for pid in _session_processes(run.pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow  # two spawned workers
def test_an_interrupted_run_with_workers_stops_without_rendering_the_rest_regression(tmp_path, monkeypatch):
    """A Ctrl-C (or an error) in a `--workers` run rendered every chunk not yet started before it stopped: all the
    drives left, minutes to hours, and then said "interrupted". Only the chunks under way (and one queued) finish."""
    from regnet_pl.data.synthetic import writer

    monkeypatch.setattr(writer, "_CHUNK_FRAMES", 1)  # 12 chunks: 2 under way, 1 queued, the rest not started

    def stop() -> None:
        raise KeyboardInterrupt

    import time

    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        generate(out, drives=1, frames=12, seed=0, workers=2, progress=False, on_frame=stop)
    written = len(list(out.rglob("*.bin")))
    assert 1 <= written <= 6
    # and nothing goes on rendering after the run ended (shutdown(cancel_futures=True) alone returned at once, and
    # the pool, its flag reset by the exit's own shutdown, rendered all 12 behind it)
    time.sleep(8)
    assert len(list(out.rglob("*.bin"))) == written


@pytest.mark.slow
def test_workers_do_not_change_the_output(kitti_out, tmp_path):
    generate(tmp_path, drives=2, frames=FRAMES, seed=0, workers=2, progress=False)
    assert _tree_digest(tmp_path) == _tree_digest(kitti_out)


# ------------------------------------------------------------------------------- a user's rig (calib.yaml)


def _euler_T(yaw_deg: float, pitch_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    """T_cam_velo of a camera looking along the LiDAR's x, turned by yaw (about LiDAR z) and pitch (about y)."""
    from regnet_pl.data.synthetic.rig import _rotation

    base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # LiDAR (x fwd, z up) → optical
    T = np.eye(4)
    T[:3, :3] = base @ _rotation(np.radians([0.0, pitch_deg, yaw_deg])).T
    T[:3, 3] = t
    return T


def _write_calib(path: Path, T: np.ndarray, K: np.ndarray | None = None, size: tuple[int, int] = (720, 1280)) -> str:
    from regnet_pl.data.rig import write_rig_calib

    if K is None:  # principal point at the image's centre
        K = np.array([[1000.0, 0.0, (size[1] - 1) / 2], [0.0, 1000.0, (size[0] - 1) / 2], [0.0, 0.0, 1.0]])
    write_rig_calib(path, K, T, size)
    return str(path)


def test_a_calib_yaml_rig_renders_its_camera_and_mounting(tmp_path):
    """The drives take the file's K, image size and T_cam_velo; the scans still land on what the images show."""
    from regnet_pl.data.kitti import KittiRawDrive
    from regnet_pl.data.rig import read_rig_calib

    # the camera 0.1 m below the LiDAR: more, and the car points that one sees and the other does not (parallax)
    # exceed _check_lidar_matches_camera's 10 % (0.45 m: 15-17 %, seeds 3 and 4)
    T = _euler_T(yaw_deg=12.0, pitch_deg=0.0, t=(0.2, -0.1, -0.3))
    calib = _write_calib(tmp_path / "calib.yaml", T)
    generate(tmp_path / "out", drives=1, frames=1, seed=3, rig=calib, progress=False)
    drive = KittiRawDrive(tmp_path / "out", DATE, "0001")
    wanted = read_rig_calib(calib)
    np.testing.assert_allclose(drive.K, wanted.K, rtol=1e-6)
    np.testing.assert_allclose(drive.T_cam_velo, wanted.T_cam_velo, atol=2e-6)
    assert drive.image_size == (720, 1280) and drive[0].image.shape == (720, 1280, 3)
    spec = DriveSpec(3, 0, 1, calib)
    rig = Drive(spec).rig
    lidar_height = 0.93 + np.linalg.inv(rig.T_velo_imu)[2, 3]
    assert lidar_height == pytest.approx(1.73, abs=0.005)  # KITTI's, as its car documents it (scene.IMU_HEIGHT_M)
    # KITTI's LiDAR leans 0.85° on the car: the camera 0.36 m ahead of it is a few mm off its 0.1 m below
    assert 0.93 + rig.T_imu_cam[2, 3] == pytest.approx(lidar_height - 0.1, abs=0.01)
    _check_lidar_matches_camera(pykitti.raw(str(tmp_path / "out"), DATE, "0001"), Drive(spec), 0)
    manifest = json.loads((tmp_path / "out" / DATE / f"{DATE}_drive_0001_sync" / MANIFEST).read_text())
    assert manifest["rig"]["file"] == calib and manifest["rig"]["image_size"] == [720, 1280]


def test_a_calib_yaml_rig_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "out"
    cases = (
        (str(tmp_path / "missing.yaml"), "missing.yaml: missing calibration file"),
        (_write_calib(tmp_path / "cm.yaml", _euler_T(0, 0, (10.0, 0.5, -30.0))),  # level with the LiDAR, in cm
         r"cm\.yaml: T_cam_velo puts the camera 31\.63 m from the LiDAR, expected at most 5 m\. Is T_cam_velo LiDAR → "
         r"camera \(not its inverse\), in metres"),
        (_write_calib(tmp_path / "low.yaml", _euler_T(0, 0, (0.0, -1.6, 0.0))),
         r"low\.yaml: T_cam_velo puts the camera at a height of 0\.13 m over the road, with the LiDAR at 1\.73 m"),
        # camera → LiDAR: level and 1.4 m up, but on its side (the review's case)
        (_write_calib(tmp_path / "inverse.yaml", np.linalg.inv(_euler_T(12, 0, (0.2, -0.1, -0.3)))),
         r"inverse\.yaml: T_cam_velo rolls the camera 10[0-9]° about its optical axis"),
        (_write_calib(tmp_path / "upside.yaml", np.diag([-1.0, -1.0, 1.0, 1.0]) @ _euler_T(0, 0, (0.0, -0.1, -0.3))),
         r"rolls the camera 179° about its optical axis .*180° is upside down"),
        (_write_calib(tmp_path / "sky.yaml", _euler_T(0, -75, (0.0, 0.0, 0.0))), "points the camera 75° up"),
        (_write_calib(tmp_path / "road.yaml", _euler_T(0, 80, (0.0, 0.0, 0.0))), "points the camera 80° down"),
        # regression: written, then refused by regnet check and every loader
        (_write_calib(tmp_path / "swapped.yaml", _euler_T(0, 0, (0.0, -0.1, -0.3)), size=(1800, 600),
                      K=np.array([[1000.0, 0.0, 899.5], [0.0, 1000.0, 299.5], [0.0, 0.0, 1.0]])),
         r"swapped\.yaml: K's principal point \(cx, cy\) = \(899.5, 299.5\) lies outside the 1800x600 \(height x "
         r"width\) image that its image_size states: is the size given as width x height\?"),
        # regression: a 2x2 image was rendered and passed regnet check
        (_write_calib(tmp_path / "tiny.yaml", _euler_T(0, 0, (0.0, -0.1, -0.3)), size=(2, 2),
                      K=np.array([[1.5, 0.0, 0.5], [0.0, 1.5, 0.5], [0.0, 0.0, 1.0]])),
         r"tiny\.yaml: its image_size states a 2x2 \(height x width\) image; a camera image is at least 32 px a side"),
        ("kitty", "rig: expected one of kitti, random or an own rig's calib.yaml, got 'kitty'"),
        (str(tmp_path), r"got '.*' \(the own-rig folder\? pass .*calib\.yaml\)"),
        # regression: written to the calib files, but the renderer's rays ignored it (10 px off at the image edge)
        (_write_calib(tmp_path / "skew.yaml", _euler_T(0, 0, (0.0, -0.1, -0.3)),
                      K=np.array([[1000.0, 30.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])),
         r"skew\.yaml: K has a skew of 30 px \(K\[0\]\[1\]\); the synthetic camera renders without skew"),
    )
    _write_calib(tmp_path / "calib.yaml", _euler_T(0, 0, (0.0, -0.1, -0.3)))
    for rig, message in cases:
        with pytest.raises(ValueError, match=message):
            generate(out, drives=1, frames=1, seed=0, rig=rig, progress=False)
    assert not out.exists()
    upper = tmp_path / "CALIB.YAML"
    upper.write_text((tmp_path / "calib.yaml").read_text())
    Drive(DriveSpec(0, 0, 1, str(upper))).rig  # noqa: B018 - the suffix in capitals is a calib.yaml too


def test_an_off_centre_principal_point_warns_once_not_once_per_drive(tmp_path):
    """Regression: the calib.yaml's warning was printed by the check before writing and again by every drive."""
    K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 85.0], [0.0, 0.0, 1.0]])  # cy 39 % of the height off the centre
    rig = _write_calib(tmp_path / "low.yaml", _euler_T(0, 0, (0.0, -0.1, -0.3)), K=K, size=(96, 320))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        generate(tmp_path / "out", drives=2, frames=1, seed=0, rig=rig, progress=False)
    assert [str(w.message) for w in caught if "principal point" in str(w.message)] == [
        f"{rig}: K's principal point (cx, cy) = (159.5, 85) lies 39% of the image's size from the centre of the "
        "96x320 (height x width) image that its image_size states: is K for another image size, or the size given "
        "as width x height?"]


def test_a_drive_of_a_calib_yaml_rig_still_warns_in_python_regression(tmp_path):
    """Quieted for generate(), which warns once before writing, Drive.rig gave a Python user's own Drive of an
    off-centre calib.yaml no warning at all."""
    K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 85.0], [0.0, 0.0, 1.0]])
    rig = _write_calib(tmp_path / "low.yaml", _euler_T(0, 0, (0.0, -0.1, -0.3)), K=K, size=(96, 320))
    with pytest.warns(UserWarning, match=r"low\.yaml: K's principal point \(cx, cy\) = \(159.5, 85\) lies 39%"):
        Drive(DriveSpec(0, 0, 1, str(rig))).rig  # noqa: B018 - the property reads the file


def test_a_calib_yaml_rig_resumes_under_another_name_and_refuses_an_edited_file(tmp_path):
    first = _write_calib(tmp_path / "a.yaml", _euler_T(0, 0, (0.0, -0.3, -0.3)), size=(376, 1240))
    out = tmp_path / "out"
    generate(out, drives=1, frames=1, seed=0, rig=first, progress=False)
    copy = tmp_path / "b.yaml"
    copy.write_text(Path(first).read_text())
    generate(out, drives=1, frames=1, seed=0, rig=str(copy), progress=False)  # the same rig: skipped
    _write_calib(Path(first), _euler_T(1, 0, (0.0, -0.3, -0.3)), size=(376, 1240))
    with pytest.raises(ValueError, match=r"rig '.*a\.yaml' with another T_cam_velo; delete it"):
        generate(out, drives=1, frames=1, seed=0, rig=first, progress=False)
    copy.write_text(Path(first).read_text())  # the edited file under the other name: it says which file it was
    with pytest.raises(ValueError, match=r"rig '.*b\.yaml' with another T_cam_velo than '.*a\.yaml' had"):
        generate(out, drives=1, frames=1, seed=0, rig=str(copy), progress=False)
    generate(tmp_path / "kitti", drives=1, frames=1, seed=0, progress=False)
    with pytest.raises(ValueError, match=r"rig='kitti' \(asked '.*a\.yaml'\)"):
        generate(tmp_path / "kitti", drives=1, frames=1, seed=0, rig=first, progress=False)
    assert synth_main(["--out", str(tmp_path / "cli"), "--rig", str(copy), "--drives", "1", "--frames", "1",
                       "--quiet"]) == 0
    assert synth_main(["--out", str(tmp_path / "cli2"), "--rig", str(tmp_path / "nope.yaml"), "--quiet"]) == 2
    with pytest.raises(ValueError, match=r"rig='.*b\.yaml' \(asked 'kitti'\)"):
        generate(tmp_path / "cli", drives=1, frames=1, seed=0, progress=False)


def test_a_calib_yaml_rig_at_another_lidar_height_puts_the_rings_on_the_road_nearer(tmp_path):
    """--lidar-height 1.0 (a low robot): the lowest beam (-24.8°) meets the road 1.0/1.73 as far out as at KITTI's
    height, and the scans still land on what the images show. (Lower, its returns fall inside the scan model's
    2 m minimum range, lidar.MIN_RANGE_M.)"""
    calib = _write_calib(tmp_path / "calib.yaml", _euler_T(0.0, 0.0, (0.0, -0.1, -0.3)))
    nearest = {}
    for height in (None, 1.0):
        out = tmp_path / f"h{height}"
        generate(out, drives=1, frames=1, seed=2, rig=calib, lidar_height_m=height, progress=False)
        data = pykitti.raw(str(out), DATE, "0001")
        spec = DriveSpec(2, 0, 1, calib, lidar_height_m=height)
        _check_lidar_matches_camera(data, Drive(spec), 0)
        manifest = json.loads((out / DATE / f"{DATE}_drive_0001_sync" / MANIFEST).read_text())
        lidar_height = manifest["rig"]["lidar_height_m"]
        assert lidar_height == pytest.approx(1.733 if height is None else height, abs=1e-3)
        points = data.get_velo(0)
        road = points[points[:, 2] < -(lidar_height - 0.05)]  # the LiDAR frame's z is up
        nearest[height] = np.percentile(np.hypot(road[:, 0], road[:, 1]), 0.5)
        expected = lidar_height / np.tan(np.radians(24.8))
        assert nearest[height] == pytest.approx(expected, rel=0.12), (height, nearest[height], expected)
    assert nearest[1.0] / nearest[None] == pytest.approx(1.0 / 1.733, rel=0.05)
    with pytest.raises(ValueError, match=r"lidar_height_m \(--lidar-height\): only with a calib\.yaml rig"):
        generate(tmp_path / "k", drives=1, frames=1, seed=0, lidar_height_m=1.0, progress=False)
    for bad in (0.1, 6.0, True, "1"):
        with pytest.raises(ValueError, match=r"lidar_height_m \(--lidar-height\): expected the LiDAR's height"):
            generate(tmp_path / "k", drives=1, frames=1, seed=0, rig=calib, lidar_height_m=bad, progress=False)
    with pytest.raises(ValueError, match=r"camera at a height of 0\.20 m over the road, with the LiDAR at 0\.30 m"):
        generate(tmp_path / "k", drives=1, frames=1, seed=0, rig=calib, lidar_height_m=0.3, progress=False)
    with pytest.raises(ValueError, match=r"rig '.*calib\.yaml' with another lidar_height_m"):
        generate(tmp_path / "h1.0", drives=1, frames=1, seed=2, rig=calib, lidar_height_m=1.2, progress=False)
    assert not (tmp_path / "k").exists()
    assert synth_main(["--out", str(tmp_path / "h1.0"), "--rig", calib, "--lidar-height", "1.0", "--drives", "1",
                       "--frames", "1", "--seed", "2", "--quiet"]) == 0  # the same drive: complete, skipped


def test_a_calib_yaml_rig_with_a_lens_distortion_says_it_is_not_rendered(tmp_path, capsys):
    from regnet_pl.data.distortion import Distortion
    from regnet_pl.data.rig import write_rig_calib

    K = np.array([[700.0, 0.0, 619.5], [0.0, 700.0, 187.5], [0.0, 0.0, 1.0]])
    calib = tmp_path / "calib.yaml"
    lens = Distortion("plumb_bob", (-0.2, 0.05, 0, 0))
    write_rig_calib(calib, K, _euler_T(0, 0, (0.0, -0.1, -0.3)), (376, 1240), lens)
    assert synth_main(["--out", str(tmp_path / "out"), "--rig", str(calib), "--drives", "1", "--frames", "1",
                       "--quiet"]) == 0
    assert f"note: the lens distortion in {calib} is not rendered; the images are those of its pinhole K" in \
        capsys.readouterr().out
    folder = tmp_path / "out" / DATE / f"{DATE}_drive_0001_sync"
    image = cv2.imread(str(folder / "image_02" / "data" / "0000000000.png"))
    assert image.shape == (376, 1240, 3)


def test_a_layout_files_min_range_keeps_the_nearest_ring_of_a_low_lidar(tmp_path):
    """At 0.6 m the lowest beam meets the road 1.4 m away (slant): inside the default 2 m minimum range, so that
    ring is lost, unless the layout file gives the sensor's own min_range_m."""
    calib = _write_calib(tmp_path / "calib.yaml", _euler_T(0.0, 0.0, (0.0, -0.1, -0.3)))
    elevations = [float(e) for e in BEAM_ELEVATIONS_DEG]
    nearest = {}
    for min_range in (None, 0.5):
        layout = {"elevations_deg": elevations} | ({} if min_range is None else {"min_range_m": min_range})
        lidar = tmp_path / f"lidar_{min_range}.yaml"
        lidar.write_text(json.dumps(layout))
        out = tmp_path / f"out_{min_range}"
        generate(out, drives=1, frames=1, seed=2, rig=calib, lidar=str(lidar), lidar_height_m=0.6, progress=False)
        manifest = json.loads((out / DATE / f"{DATE}_drive_0001_sync" / MANIFEST).read_text())
        assert manifest["lidar"].get("min_range_m") == min_range  # absent at the default: older manifests match
        points = pykitti.raw(str(out), DATE, "0001").get_velo(0)
        assert np.linalg.norm(points[:, :3], axis=1).min() >= (min_range or 2.0) - 0.1  # range noise: 2 cm
        road = points[points[:, 2] < -0.55]
        nearest[min_range] = np.percentile(np.hypot(road[:, 0], road[:, 1]), 0.5)
    assert nearest[0.5] == pytest.approx(0.6 / np.tan(np.radians(24.8)), rel=0.12)
    assert nearest[None] > np.sqrt(2.0**2 - 0.6**2) - 0.05  # the slant range of 2 m, on the road
    bad = tmp_path / "bad.yaml"
    bad.write_text(json.dumps({"elevations_deg": elevations, "min_range_m": 0.0}))
    with pytest.raises(ValueError, match=r"bad\.yaml: LiDAR .*: min_range_m must be a number of metres in 0\.1\.\.10"):
        generate(tmp_path / "x", drives=1, frames=1, seed=0, lidar=str(bad), progress=False)


def test_an_image_size_beyond_the_machines_memory_is_refused_before_writing_regression(tmp_path, capsys):
    """image_size [100000, 100000] ran into numpy's MemoryError (a 33-line traceback) after the drive's folder was
    made, and the folder then refused the corrected rig as another one."""
    text = (Path(__file__).resolve().parents[1] / "conf" / "rigs" / "example_720p.yaml").read_text()
    rig = tmp_path / "huge.yaml"
    rig.write_text(text.replace("[1000.0, 0.0, 639.5]", "[80000.0, 0.0, 49999.5]")
                   .replace("[0.0, 1000.0, 359.5]", "[0.0, 80000.0, 49999.5]")
                   .replace("image_size: [720, 1280]", "image_size: [100000, 100000]"))
    out = tmp_path / "out"
    assert synth_main(["--out", str(out), "--drives", "1", "--frames", "1", "--rig", str(rig), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"regnet synth: error: {rig}: image_size 100000x100000 needs about 2794.0 GiB") \
        and err.count("\n") == 1
    assert not out.exists()


def test_synth_refuses_a_date_folder_of_recorded_drives_regression(tmp_path, kitti_sample_root, capsys):
    """`regnet synth --out` a copy of KITTI raw wrote a synthetic drive beside the recorded one (the calibration files
    are byte for byte KITTI's), and a fit over the folder then mixed synthetic and real drives without a word."""
    real = tmp_path / "kitti"
    shutil.copytree(kitti_sample_root, real)
    date = next(d.name for d in real.iterdir() if d.is_dir())
    before = sorted(p.name for p in (real / date).iterdir())
    assert synth_main(["--out", str(real), "--drives", "1", "--frames", "1", "--date", date, "--quiet"]) == 2
    assert "not written by `regnet synth`" in capsys.readouterr().err
    assert sorted(p.name for p in (real / date).iterdir()) == before
    # regression: under another date the synthetic drives went into a date folder of their own beside the real one
    assert synth_main(["--out", str(real), "--drives", "1", "--frames", "1", "--date", "2012_01_01", "--quiet"]) == 2
    assert "_drive_unknown_sync: a drive not written by `regnet synth`" in capsys.readouterr().err
    assert sorted(p.name for p in real.iterdir()) == [date]


def test_synth_refuses_an_out_that_is_a_date_or_drive_folder_regression(tmp_path, kitti_sample_root, capsys):
    """`regnet synth --out` a KITTI date folder (or a drive's folder) wrote <date>/<date>_drive_0001_sync inside it,
    among the recording's files, where the refusal of a root with recorded drives did not look."""
    real = tmp_path / "kitti"
    shutil.copytree(kitti_sample_root, real)
    date_dir = next(d for d in real.iterdir() if d.is_dir())
    drive_dir = next(date_dir.glob("*_drive_*_sync"))
    before = sorted(map(str, real.rglob("*")))
    for out, message in ((date_dir, f"{date_dir}: a KITTI date folder (calib_cam_to_cam.txt in it); --out is the "
                                    f"root above the date folders"),
                         (drive_dir, f"{drive_dir}: a KITTI drive folder; --out is the root above"),
                         (drive_dir / "synthetic", f"inside the KITTI drive folder {drive_dir}; --out is the root")):
        assert synth_main(["--out", str(out), "--drives", "1", "--frames", "1", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("regnet synth: error: ") and message in err and err.count("\n") == 1, err
    assert sorted(map(str, real.rglob("*"))) == before


def test_synth_refuses_an_out_that_is_a_file_regression(tmp_path, capsys):
    """`regnet synth --out afile` said "[Errno 20] Not a directory: 'afile/2011_09_26/…'", naming no option."""
    afile = tmp_path / "afile"
    afile.write_text("mine")
    assert synth_main(["--out", str(afile), "--drives", "1", "--frames", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{afile}: exists and is not a folder; --out is the root above the date folders" in err, err
    assert afile.read_text() == "mine"


def test_frame_bytes_bounds_the_written_frames(kitti_out, random_out):
    """The disk check's bound is above every frame written (KITTI and random rigs) and within 50 % of the largest (the
    PNGs compress to 53-90 % of the raw pixels)."""
    for root in (kitti_out, random_out):
        for manifest in root.glob(f"*/*/{MANIFEST}"):
            have = json.loads(manifest.read_text())
            rig = "random" if root == random_out else "kitti"
            bound = frame_bytes(Drive(DriveSpec(have["seed"], have["drive_index"], have["frames"], rig)))
            folder = manifest.parent
            sizes = [sum(f.stat().st_size for f in folder.glob(f"*/data/{k:010d}.*")) for k in range(have["frames"])]
            assert max(sizes) < bound < 1.5 * max(sizes), (folder, sizes, bound)


def test_a_run_beyond_the_free_disk_is_refused_before_writing_regression(tmp_path, monkeypatch, capsys):
    """`regnet synth --frames 100000` started rendering for hours and ended with a full disk; it is refused at once,
    naming what it needs and what is free, and a rerun of complete drives needs no space."""
    out = tmp_path / "out"
    generate(out, drives=1, frames=1, seed=0, progress=False)
    bound = frame_bytes(Drive(DriveSpec(0, 0, 1, "kitti")))
    free = int(1.5 * bound)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(free * 10, free * 9, free))
    assert generate(out, drives=1, frames=1, seed=0, progress=False)  # nothing to write
    before = sorted(map(str, tmp_path.rglob("*")))
    for where, args in ((out, ["--drives", "3", "--frames", "1"]),
                        (tmp_path / "new", ["--drives", "1", "--frames", "2"])):
        assert synth_main(["--out", str(where), *args, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err == (f"regnet synth: error: {where}: the 2 frames to write need up to {2 * bound / 2**20:.1f} MiB, "
                       f"and its disk has {free / 2**20:.1f} MiB free; give fewer --frames or --drives, or another "
                       "--out\n")
        assert sorted(map(str, tmp_path.rglob("*"))) == before
    assert synth_main(["--out", str(tmp_path / "new" / "deeper"), "--drives", "1", "--frames", "1", "--quiet"]) == 0
