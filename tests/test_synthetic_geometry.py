"""float64 oracles of the synthetic drives' geometry, on tiny scenes: the camera's pixel rays (fx ≠ fy, off-centre
principal point) and where shadows fall, the LiDAR's returns in its own frame on a known road (range noise,
reflectance), the range culling, a random rig's mounting, the OXTS poses and rates pykitti reads back, and the files
read back being the frames rendered; and which folder the disk-space check asks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pykitti
import pytest

from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.data.synthetic import Drive, DriveSpec, kitti_rig, random_rig
from regnet_pl.data.synthetic import oxts as oxts_mod
from regnet_pl.data.synthetic.camera import depth_material
from regnet_pl.data.synthetic.lidar import HDL64E, RANGE_NOISE_M, beam_directions, scan
from regnet_pl.data.synthetic.raycast import BOX, RayGrid, cast
from regnet_pl.data.synthetic.rig import RANDOM_CAMERA_TRANSLATION_M, RANDOM_LIDAR_TRANSLATION_M
from regnet_pl.data.synthetic.scene import GRAVITY, IMU_HEIGHT_M, Mat, Primitives, build_scene, rotation_rpy
from regnet_pl.data.synthetic.surface import ground_material

DATE = "2011_09_26"


def _street():
    return build_scene(np.random.default_rng(0), 1.0).street


def _box(center, half, yaw) -> Primitives:
    return Primitives(np.array([center], float), np.array([half], float), np.array([yaw], float), np.zeros((1, 2)),
                      np.array([int(Mat.BUILDING)]), np.full((1, 3), 0.5), np.zeros((1, 4)))


@np.errstate(all="ignore")
def _box_t(d: np.ndarray, o: np.ndarray, c: np.ndarray, h: np.ndarray, yaw: float) -> np.ndarray:
    """float64 slab test: ray parameter of rays o + t·d (d n×3, o 3 or n×3) on the box (centre c, half sizes h, yaw)."""
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    ol, dl = (o - c) @ R, d @ R
    t1, t2 = (-h - ol) / dl, (h - ol) / dl
    tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    return np.where((tn <= tf) & (tn > 0), tn, np.inf)


def test_camera_depth_is_the_float64_pinhole_of_its_K_with_fx_fy_cx_cy_apart():
    """Pixel (u, v) (centres at integers) sees along K⁻¹(u, v, 1): a camera with fx ≠ fy and an off-centre principal
    point, 1.5 m over the road, pitched down, with a box ahead: the depth of every pixel is the float64 one."""
    K = np.array([[90.0, 0.0, 37.3], [0.0, 60.0, 22.8], [0.0, 0.0, 1.0]])
    size = (48, 80)
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera x right, y down, z forward
    T = np.eye(4)
    T[:3, :3] = rotation_rpy(0.02, 0.15, 0.1) @ base  # camera → street
    T[:3, 3] = [0.0, 0.4, 1.5]
    center, half, yaw = np.array([12.0, 1.5, 1.0]), np.array([1.0, 0.8, 1.0]), 0.3
    depth, mat = depth_material({BOX: _box(center, half, yaw)}, _street(), K, size, T)
    u, v = np.meshgrid(np.arange(size[1], dtype=np.float64), np.arange(size[0], dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3) @ T[:3, :3].T
    with np.errstate(divide="ignore"):
        ground = np.where(d[:, 2] < 0, -T[2, 3] / d[:, 2], np.inf)
    box = _box_t(d, T[:3, 3], center, half, yaw)
    want = np.minimum(ground, box).reshape(size)
    finite = want < 1e3  # the horizon's ground, km away, is where float32 and float64 part
    assert finite.mean() > 0.5 and (box < ground).sum() > 100
    np.testing.assert_allclose(depth[finite], want[finite], rtol=2e-4)
    assert (mat[np.isinf(want)] == Mat.SKY).all()
    assert (mat.ravel()[box < ground] == Mat.BUILDING).all()


def test_lidar_returns_on_a_bare_road_lie_on_it_along_their_beams_in_the_lidar_frame():
    """A scan of the empty street from a tilted pose: every point, taken to the street by T_street_velo (float64),
    lies on z = 0 up to the 2 cm range noise along its ray, on one of the beams' directions, stored ring by ring
    from the top and each ring by increasing azimuth from behind."""
    drive = Drive(DriveSpec(0, 0, 1, "kitti"))
    T = drive.poses(0)[0].copy()
    T[:3, :3] = rotation_rpy(0.03, -0.04, 0.7) @ T[:3, :3]  # tilted: the frames' difference shows
    points = scan({}, drive.scene.street, T, np.random.default_rng(0), HDL64E)
    p = points[:, :3].astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    d = (p / r[:, None]) @ T[:3, :3].T
    residual = r - (-T[2, 3] / d[:, 2])  # range minus the float64 range of the road along the point's own ray
    assert len(p) > 50_000 and (d[:, 2] < 0).all()
    assert abs(residual.mean()) < 1e-3 and residual.std() == pytest.approx(RANGE_NOISE_M, rel=0.1)
    # on a beam: the nearest of the model's ray directions (velodyne frame) is the point's own to float32 precision
    beams = beam_directions(HDL64E)[::-1]  # top beam first, as stored
    el = np.degrees(np.arcsin(p[:, 2] / r))
    ring = np.abs(el[:, None] - np.asarray(HDL64E.elevations_deg)[None]).argmin(1)
    assert np.all(np.diff(ring) >= 0)
    az = np.arctan2(p[:, 1], p[:, 0])
    for b in np.unique(ring):
        a = az[ring == b]
        assert np.all(np.diff(a) > 0) and a[0] < -np.pi + 0.2
    # and on its beam's own azimuth column: beam b's column j looks at −π + (j + δ_b)·2π/steps
    first = np.arctan2(beams[:, 0, 1], beams[:, 0, 0])  # column 0, −π + δ_b·step
    column = (az - first[ring]) / (2 * np.pi / HDL64E.azimuth_steps)
    assert np.abs(column - np.round(column)).max() < 0.01
    # reflectance (textures._REFLECTANCE: road 0.1, yard 0.35) of the surface under each point, fading with incidence
    q = p @ T[:3, :3].T + T[:3, 3]
    mat = ground_material(q[:, 0], q[:, 1], drive.scene.street)
    want = np.where(mat == Mat.ROAD, 0.1, 0.35) * (0.35 + 0.65 * np.abs(d[:, 2]))
    for m in (Mat.ROAD, Mat.YARD):
        assert (mat == m).sum() > 5000
        assert np.median(points[mat == m, 3] - want[mat == m]) == pytest.approx(0.0, abs=0.006), m


def test_oxts_poses_read_back_by_pykitti_are_the_trajectory_in_enu_float64(tmp_path):
    """pykitti's T_w_imu (Mercator of lat/lon, roll/pitch/yaw) is the IMU's street pose turned by heading_enu about
    z, relative to the first packet, to 1 mm and 1e-6 rad; velocities, specific forces and rates are the trajectory's
    own derivatives, in ENU (vn, ve), the level axes (f/l/u) and the body axes (x/y/z)."""
    from pykitti.utils import load_oxts_packets_and_poses

    scene = Drive(DriveSpec(4, 0, 4, "kitti")).scene
    files = []
    for k in range(4):  # the lines writer.write_frame writes, read by pykitti.raw's own reader
        files.append(tmp_path / f"{k:010d}.txt")
        files[-1].write_text(oxts_mod.format_packet(oxts_mod.packet(scene, oxts_mod.frame_time(k))))
    data = load_oxts_packets_and_poses([str(f) for f in files])
    c, s = np.cos(scene.heading_enu), np.sin(scene.heading_enu)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p0 = scene.trajectory.position(np.array([0.0]))[0]
    h = 1e-4
    for k, packet in enumerate(data):
        t = k / 10.0
        T = scene.trajectory.pose(t)
        np.testing.assert_allclose(packet.T_w_imu[:3, :3], Rz @ T[:3, :3], atol=1e-6)
        np.testing.assert_allclose(packet.T_w_imu[:3, 3], Rz @ (T[:3, 3] - p0), atol=1e-3)
        pos = lambda t: Rz @ scene.trajectory.position(np.array([t]))[0]  # noqa: E731
        rot = lambda t: Rz @ scene.trajectory.pose(t)[:3, :3]  # noqa: E731
        v = (pos(t + h) - pos(t - h)) / (2 * h)
        a = (pos(t + h) - 2 * pos(t) + pos(t - h)) / h**2 + [0.0, 0.0, GRAVITY]
        W = (rot(t + h) - rot(t - h)) / (2 * h) @ rot(t).T  # [ω]× in ENU
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        R, yaw = rot(t), packet.packet.yaw
        level = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        q = packet.packet
        np.testing.assert_allclose([q.ve, q.vn], v[:2], atol=1e-5)
        np.testing.assert_allclose([q.vf, q.vl, q.vu], level.T @ v, atol=1e-5)
        np.testing.assert_allclose([q.ax, q.ay, q.az], R.T @ a, atol=1e-3)
        np.testing.assert_allclose([q.af, q.al, q.au], level.T @ a, atol=1e-3)
        np.testing.assert_allclose([q.wx, q.wy, q.wz], R.T @ w, atol=1e-5)
        np.testing.assert_allclose([q.wf, q.wl, q.wu], level.T @ w, atol=1e-5)
        np.testing.assert_allclose([q.roll, q.pitch], scene.trajectory.attitude(np.array([t]))[0, :2], atol=1e-12)


def test_the_files_read_back_are_the_frames_rendered(tiny_synthetic_root):
    """The PNG (RGB, not BGR), the .bin (float32 x, y, z, r) and the OXTS line a loader reads are byte for byte what
    the drive renders; the calibration read is the rig that rendered them."""
    drive = Drive(DriveSpec(0, 1, 3, "kitti"))
    loaded = KittiRawDrive(tiny_synthetic_root, DATE, "0002")
    np.testing.assert_allclose(loaded.T_cam_velo, drive.rig.T_cam_velo, atol=1e-12)
    np.testing.assert_allclose(loaded.K, drive.rig.K, atol=1e-12)
    image, points = drive.frame(2)
    frame = loaded[2]
    np.testing.assert_array_equal(frame.image, image)
    np.testing.assert_array_equal(frame.points, points)
    folder = tiny_synthetic_root / DATE / f"{DATE}_drive_0002_sync"
    line = (folder / "oxts" / "data" / "0000000002.txt").read_text()
    assert line == oxts_mod.format_packet(oxts_mod.packet(drive.scene, 0.2))
    # the sky is blue: a BGR file read as RGB would make it red
    sky = np.asarray(pykitti.raw(str(tiny_synthetic_root), DATE, "0002").get_cam2(2))[drive.depth(2)[1] == Mat.SKY]
    assert len(sky) > 1000 and sky[:, 2].mean() > sky[:, 0].mean() + 10


def test_an_object_whose_centre_is_out_of_range_is_hit_where_its_face_is_in_range():
    """A wall 100 m ahead, 60 m deep (centre 130 m away): the range culling keeps it for a 121 m sensor."""
    az = np.linspace(-0.2, 0.2, 32)
    dirs = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], -1)[None].repeat(8, 0)
    grid = RayGrid.from_dirs(dirs.astype(np.float32), (8, 32))
    full = lambda c, h, y: (np.zeros(len(c), int), np.full(len(c), 8), np.zeros(len(c), int), np.full(len(c), 32))  # noqa: E731
    hits = cast(grid, full, {BOX: _box([130.0, 0.0, 1.73], [30.0, 40.0, 5.0], 0.0)}, np.array([0.0, 0.0, 1.73]), 121.0)
    t = grid.untile(hits.t)
    np.testing.assert_allclose(t, np.broadcast_to(100.0 / np.cos(az), t.shape), rtol=1e-5)
    assert (grid.untile(hits.kind) == BOX).all()


def test_a_random_rig_keeps_the_camera_and_the_lidar_near_kittis_places_on_the_car():
    """The camera moves by at most RANDOM_CAMERA_TRANSLATION_M per axis on the car, the LiDAR by at most
    RANDOM_LIDAR_TRANSLATION_M per axis relative to the camera (in the camera's frame): float64, 20 rigs."""
    kitti = kitti_rig()
    for seed in range(20):
        rig = random_rig(np.random.default_rng(seed))
        move = np.linalg.inv(kitti.T_imu_cam) @ rig.T_imu_cam  # the camera's move, in KITTI's camera frame
        assert np.abs(move[:3, 3]).max() <= RANDOM_CAMERA_TRANSLATION_M + 1e-6
        assert IMU_HEIGHT_M + rig.T_imu_cam[2, 3] == pytest.approx(1.65, abs=0.1)
        lidar = np.linalg.inv(kitti.T_cam_velo) @ rig.T_cam_velo
        assert np.abs(lidar[:3, 3]).max() <= RANDOM_LIDAR_TRANSLATION_M + 1e-6


def test_the_road_is_darker_where_a_float64_shadow_ray_meets_a_box():
    """Under a clear sky, the road pixels whose ray towards the sun (float64) meets a pole-like box are in its
    shadow: darker by far than the sunlit road (only the sky lights them)."""
    import dataclasses

    from regnet_pl.data.synthetic.camera import render

    scene = build_scene(np.random.default_rng(0), 1.0)
    sun = np.array([np.cos(0.5) * np.cos(2.0), np.cos(0.5) * np.sin(2.0), np.sin(0.5)])
    light = dataclasses.replace(scene.lighting, clouds=0.0, sun_dir=sun)
    K, size = np.array([[60.0, 0.0, 40.0], [0.0, 60.0, 30.0], [0.0, 0.0, 1.0]]), (60, 80)
    T = np.eye(4)
    T[:3, :3] = rotation_rpy(0.0, 0.5, 0.0) @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = [0.0, 0.0, 3.0]
    box = _box([8.0, -3.0, 2.0], [1.0, 1.0, 2.0], 0.0)
    box.mat[:] = int(Mat.POLE)
    image = render({BOX: box}, scene.street, light, K, size, T, np.random.default_rng(0)).astype(float).mean(2)
    depth, mat = depth_material({BOX: box}, scene.street, K, size, T)
    u, v = np.meshgrid(np.arange(size[1], dtype=np.float64), np.arange(size[0], dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3) @ T[:3, :3].T
    points = T[:3, 3] + d * depth.reshape(-1, 1)
    shadow = np.isfinite(_box_t(np.broadcast_to(sun, points.shape), points, box.center[0], box.size[0], 0.0))
    road = (mat == Mat.ROAD).ravel()
    assert (road & shadow).sum() > 15 and (road & ~shadow).sum() > 1000
    assert image.ravel()[road & shadow].mean() < 0.8 * image.ravel()[road & ~shadow].mean()


@pytest.mark.parametrize("skew", [30.0, -30.0])
def test_a_calib_yaml_with_a_skew_of_either_sign_is_refused(tmp_path, skew):
    """The renderer's rays take fx, fy, cx, cy only: a K with skew (negative too) would be written and not rendered."""
    from regnet_pl.data.frame import DataError
    from regnet_pl.data.synthetic.rig import file_rig

    text = (Path(__file__).resolve().parents[1] / "conf" / "rigs" / "example_720p.yaml").read_text()
    calib = tmp_path / "calib.yaml"
    calib.write_text(text.replace("[1000.0, 0.0, 639.5]", f"[1000.0, {skew}, 639.5]"))
    with pytest.raises(DataError, match=rf"calib\.yaml: K has a skew of {skew:g} px"):
        file_rig(calib)


def test_the_free_space_is_asked_of_out_or_its_nearest_existing_parent(tmp_path, monkeypatch):
    """The disk-space check asks the folder the frames go to: --out itself when it exists (a mount point of its own),
    else its nearest existing parent (--out a/b/c with none of them made yet)."""
    import shutil

    from regnet_pl.data.synthetic.writer import _check_space

    asked = []

    def disk_usage(path):
        assert Path(path).is_dir(), path
        asked.append(Path(path))
        return shutil._ntuple_diskusage(1 << 50, 0, 1 << 50)

    monkeypatch.setattr(shutil, "disk_usage", disk_usage)
    plan = [(DriveSpec(0, 0, 1, "kitti"), DATE, tmp_path, [0], False)]
    mount = tmp_path / "mount"
    mount.mkdir()
    for out, nearest in ((tmp_path / "a" / "b" / "c", tmp_path), (mount, mount)):
        _check_space(out, plan)
        assert asked[-1] == nearest
