"""Lens distortion of an own rig's camera: OpenCV's undistort as the oracle, float64 geometry (points projected
through the lens land where the pinhole K puts them once undistorted), a distorted rig folder that reads as
the pinhole one, the written calibration, `regnet check`, and OnlineMonitor."""

from __future__ import annotations

import pickle
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from PIL import Image

from regnet_pl.data.distortion import Distortion, Undistorter
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.data.rig import OwnRigFolder, main, read_rig_calib, write_rig_calib

K = np.array([[700.0, 0.0, 610.0], [0.0, 700.0, 185.0], [0.0, 0.0, 1.0]])
SIZE = (375, 1242)
LENSES = {
    "plumb_bob": Distortion("plumb_bob", (-0.28, 0.09, 0.001, -0.0007, -0.01)),
    "plumb_bob4": Distortion("plumb_bob", (-0.2, 0.05, 0.0, 0.001)),
    "rational_polynomial": Distortion("rational_polynomial", (-0.25, 0.08, 0.001, 0.0005, 0.0, 0.02, 0.0, 0.0)),
    "equidistant": Distortion("equidistant", (0.05, -0.01, 0.002, -0.0005)),
}


def project_through_lens(X: np.ndarray, lens: Distortion, K: np.ndarray = K) -> np.ndarray:
    """Camera-frame points (N×3, metres) to the distorted image (N×2 pixels), by OpenCV's models."""
    D, zero = np.asarray(lens.coefficients), np.zeros(3)
    if lens.model == "equidistant":
        return cv2.fisheye.projectPoints(X[:, None], zero, zero, K, D)[0][:, 0]
    return cv2.projectPoints(X, zero, zero, K, D)[0][:, 0]


def distort_image(image: np.ndarray, lens: Distortion, K: np.ndarray) -> np.ndarray:
    """What the camera would have recorded of the pinhole ``image``: each distorted pixel samples the pinhole
    pixel its ray goes through, found in float64 by Newton's method on OpenCV's plumb_bob model."""
    h, w = image.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    target = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], -1)
    k1, k2, p1, p2, k3 = (*lens.coefficients, 0.0)[:5]

    def distort(p: np.ndarray) -> np.ndarray:
        x, y = p[..., 0], p[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return np.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                         y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], -1)

    p, eps = target.copy(), 1e-7
    for _ in range(30):
        f = distort(p) - target
        J = np.stack([(distort(p + [eps, 0]) - distort(p - [eps, 0])) / (2 * eps),
                      (distort(p + [0, eps]) - distort(p - [0, eps])) / (2 * eps)], -1)
        p = p - np.linalg.solve(J, f[..., None])[..., 0]
    back = project_through_lens(np.concatenate([p.reshape(-1, 2), np.ones((h * w, 1))], 1), lens, K)
    assert np.abs(back - np.stack([u, v], -1).reshape(-1, 2)).max() < 1e-6  # Newton converged
    maps = np.stack([p[..., 0] * K[0, 0] + K[0, 2], p[..., 1] * K[1, 1] + K[1, 2]], -1).astype(np.float32)
    return cv2.remap(image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@pytest.fixture(scope="module")
def drive(kitti_sample_root: Path) -> KittiRawDrive:
    return KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown")


@pytest.mark.parametrize("name", LENSES)
def test_undistortion_is_opencvs(drive: KittiRawDrive, name: str) -> None:
    lens, image = LENSES[name], drive[0].image
    D = np.asarray(lens.coefficients)
    if lens.model == "equidistant":
        expected = cv2.fisheye.undistortImage(image, K, D, Knew=K)
    else:
        expected = cv2.undistort(image, K, D)
    ours = Undistorter(K, lens, SIZE, "test")(image)
    assert ours.shape == image.shape and ours.dtype == np.uint8
    assert np.abs(ours.astype(int) - expected).max() <= 1


@pytest.mark.parametrize("name", LENSES)
def test_points_seen_through_the_lens_land_where_the_pinhole_puts_them(name: str) -> None:
    """The float64 oracle: a bright dot at each point's distorted pixel, undistorted, is centred on K · X / z."""
    lens = LENSES[name]
    rng = np.random.default_rng(0)
    u0, v0 = rng.uniform(60, SIZE[1] - 60, 12), rng.uniform(40, SIZE[0] - 40, 12)
    z = rng.uniform(5, 40, 12)
    X = np.stack([(u0 - K[0, 2]) / K[0, 0] * z, (v0 - K[1, 2]) / K[1, 1] * z, z], axis=1)
    seen = project_through_lens(X, lens)
    undistort = Undistorter(K, lens, SIZE, "test")
    ys, xs = np.mgrid[0:SIZE[0], 0:SIZE[1]]
    for (ud, vd), u, v in zip(seen, u0, v0, strict=True):
        dot = np.exp(-((xs - ud) ** 2 + (ys - vd) ** 2) / (2 * 2.0 ** 2))
        out = undistort((255 * dot).astype(np.uint8)[..., None].repeat(3, axis=2))[..., 0].astype(np.float64)
        near = (np.abs(xs - u) < 12) & (np.abs(ys - v) < 12)
        weight = out * near
        centre = ((weight * xs).sum() / weight.sum(), (weight * ys).sum() / weight.sum())
        assert np.hypot(centre[0] - u, centre[1] - v) < 0.15, (name, centre, (u, v), (ud, vd))


@pytest.mark.parametrize("fy", [700.0, 640.0])  # fy ≠ fx: the skew term is skew · y with y = (v − cy) / fy
@pytest.mark.parametrize("name", ["plumb_bob", "rational_polynomial", "equidistant"])
def test_a_skewed_K_undistorts_by_the_whole_matrix_regression(name: str, fy: float) -> None:
    """OpenCV's maps distort with fx, fy, cx, cy alone: with 20 px of skew pixels moved by up to 7 px (found by an
    own-rig review). Oracle, float64: undistorted pixel → K⁻¹ → the lens (identity K) → K, skew included."""
    lens, K_skew = LENSES[name], K.copy()
    K_skew[0, 1], K_skew[1, 1] = 20.0, fy
    map_u, map_v = cv2.convertMaps(*Undistorter(K_skew, lens, SIZE, "test")._maps, cv2.CV_32FC1)
    rng = np.random.default_rng(0)
    u, v = rng.integers(100, SIZE[1] - 100, 50), rng.integers(50, SIZE[0] - 50, 50)
    rays = (np.linalg.inv(K_skew) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)).T
    normalized = project_through_lens(rays, lens, np.eye(3))
    expected = (K_skew @ np.concatenate([normalized, np.ones((len(u), 1))], 1).T).T[:, :2]
    got = np.stack([map_u[v, u], map_v[v, u]], 1)
    assert np.abs(got - expected).max() < 1 / 16  # the fixed-point maps' 1/32 px steps
    no_lens = Distortion("plumb_bob", (0.0,) * 5)
    map_u, map_v = cv2.convertMaps(*Undistorter(K_skew, no_lens, SIZE, "test")._maps, cv2.CV_32FC1)
    ys, xs = np.mgrid[0:SIZE[0], 0:SIZE[1]]
    assert np.abs(map_u - xs).max() < 1 / 16 and np.abs(map_v - ys).max() < 1 / 16  # no lens: no move


def _distorted_rig(drive: KittiRawDrive, root: Path, lens: Distortion | None, frames: int = 2) -> Path:
    """An own-rig folder of the sample's frames as seen through ``lens`` (a plumb_bob one; other models: the
    pinhole images, for tests of the calibration file only)."""
    (root / "images").mkdir(parents=True)
    (root / "points").mkdir()
    for i in range(frames):
        seen = lens is not None and lens.model == "plumb_bob"
        image = distort_image(drive[i].image, lens, drive.K) if seen else drive[i].image
        Image.fromarray(image).save(root / "images" / f"{i:06d}.png")
        shutil.copy(drive.point_files[i], root / "points" / f"{i:06d}.bin")
    write_rig_calib(root / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size, lens)
    return root


def test_a_distorted_rig_reads_as_the_pinhole_one(drive: KittiRawDrive, tmp_path: Path) -> None:
    lens = Distortion("plumb_bob", (-0.25, 0.07, 0.0008, -0.0005, 0.0))
    rig = OwnRigFolder(_distorted_rig(drive, tmp_path / "rig", lens))
    def error(image: np.ndarray) -> float:
        """Mean grey-level difference to the pinhole image, both blurred: the two bilinear resamplings (the
        camera's, then ours) blur the fine texture, which is not what is measured here."""
        blur = [cv2.GaussianBlur(im.astype(np.float64), (0, 0), 2.0) for im in (image, drive[1].image)]
        return float(np.abs(blur[0] - blur[1])[40:-40, 120:-120].mean())  # a barrel lens misses the corners

    ours = error(rig[1].image)
    raw = error(np.asarray(Image.open(tmp_path / "rig" / "images" / "000001.png")))
    assert ours < 0.8 and raw > 20 * ours, (ours, raw)
    np.testing.assert_array_equal(rig.K, drive.K)  # the pinhole camera is the calibration's K
    np.testing.assert_array_equal(rig[1].points, drive[1].points)
    # a crop comes after the undistortion: it cuts the undistorted image
    cropped = OwnRigFolder(tmp_path / "rig", crop=(370, 1224))[1].image
    window = cropped.shape
    np.testing.assert_array_equal(cropped, rig[1].image[SIZE[0] - window[0]:, 9:9 + window[1]])
    clone = pickle.loads(pickle.dumps(rig))  # DataLoader workers get the maps
    np.testing.assert_array_equal(clone[0].image, rig[0].image)


def test_the_written_calibration_keeps_the_distortion(drive: KittiRawDrive, tmp_path: Path) -> None:
    lens = LENSES["equidistant"]
    rig = OwnRigFolder(_distorted_rig(drive, tmp_path / "rig", lens, frames=1))
    T = drive.T_cam_velo.copy()
    T[0, 3] += 0.05
    out = rig.write_calibration(T, tmp_path / "estimate.yaml")
    calib = read_rig_calib(out)
    assert calib.distortion == lens
    np.testing.assert_array_equal(calib.T_cam_velo, T)
    data = yaml.safe_load(out.read_text())
    assert data["distortion_model"] == "equidistant" and data["distortion"] == list(lens.coefficients)
    pinhole = OwnRigFolder(_distorted_rig(drive, tmp_path / "pinhole", None, frames=1))
    assert pinhole.distortion is None and "distortion" not in pinhole.write_calibration(T, tmp_path / "p.yaml"
                                                                                          ).read_text()


def test_check_names_the_distortion_and_warns_about_coefficients_that_are_not_the_cameras(
        drive: KittiRawDrive, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = _distorted_rig(drive, tmp_path / "rig", Distortion("plumb_bob", (-0.25, 0.07, 0.0, 0.0)), frames=1)
    assert main([str(rig)]) == 0
    out = capsys.readouterr().out
    assert ("distortion: plumb_bob [-0.25, 0.07, 0.0, 0.0] (images undistorted to the pinhole camera of "
            "calib.yaml's K, 100 %") in out
    assert "warnings" not in out
    # coefficients for normalised coordinates given as if for pixels, say: little of the image is left
    write_rig_calib(rig / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size,
                    Distortion("plumb_bob", (25.0, 0.0, 0.0, 0.0)))
    assert main([str(rig)]) == 0
    out = capsys.readouterr().out
    assert "warnings (1):" in out and "% of the undistorted 375x1242 image with camera pixels" in out
    with pytest.warns(UserWarning, match=r"calib.yaml: the plumb_bob distortion \[25.0, 0.0, 0.0, 0.0\] leaves"):
        OwnRigFolder(rig)


@pytest.mark.parametrize("model", ["plumb_bob", "rational_polynomial"])
def test_coefficients_in_matlabs_order_are_warned_of_regression(drive: KittiRawDrive, tmp_path: Path, model: str,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """KITTI camera 0's k1, k2, k3 followed by p1, p2 (MATLAB's RadialDistortion and TangentialDistortion joined)
    passed `regnet check` without a word, its undistorted image off by 40-76 px at the edges (15 px in the median)."""
    k1, k2, p1, p2, k3 = -0.3728755, 0.2037299, 0.002219027, 0.001383707, -0.07233722
    rest = (0.0, 0.0, 0.0) if model == "rational_polynomial" else ()
    right = _distorted_rig(drive, tmp_path / "rig", None, frames=1)
    write_rig_calib(right / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size,
                    Distortion(model, (k1, k2, p1, p2, k3, *rest)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        OwnRigFolder(right)
    write_rig_calib(right / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size,
                    Distortion(model, (k1, k2, k3, p1, p2, *rest)))
    assert main([str(right)]) == 0
    out = capsys.readouterr().out
    assert "warnings (1):" in out and (f"tangential coefficients p1, p2 = {k3:g}, {p1:g}, where lenses have a few "
                                       "1e-3: is the order k1, k2, p1, p2, k3 (OpenCV's; MATLAB lists k3 with k1, "
                                       "k2)?") in out, out
    with pytest.warns(UserWarning, match=rf"calib.yaml: the {model} distortion .* has tangential coefficients"):
        OwnRigFolder(right)


def test_online_monitor_undistorts_live_frames_as_the_folder_does(drive: KittiRawDrive, tmp_path: Path,
                                                                  smoke_expert_ckpt: Path) -> None:
    from regnet_pl.cascade import Cascade
    from regnet_pl.monitor import OnlineMonitor

    lens = LENSES["plumb_bob"]
    _distorted_rig(drive, tmp_path / "rig", lens, frames=1)
    (tmp_path / "cascade.yaml").write_text(f"name: tiny\nexperts:\n  - {smoke_expert_ckpt}\n")
    cascade = Cascade.from_yaml(tmp_path / "cascade.yaml")
    # a bad distortion is refused at once, not by every frame as if each frame were bad
    with pytest.raises(DataError, match="OnlineMonitor: distortion: the plumb_bob model takes 4 or 5"):
        OnlineMonitor(cascade, drive.T_cam_velo, K=drive.K, distortion=Distortion("plumb_bob", (0.1,)))
    with pytest.raises(TypeError, match=r"distortion: expected a regnet_pl.data.distortion.Distortion"):
        OnlineMonitor(cascade, drive.T_cam_velo, K=drive.K, distortion=[0.1, 0.0, 0.0, 0.0])
    monitor = OnlineMonitor(cascade, drive.T_cam_velo, K=drive.K, distortion=lens)
    raw = np.asarray(Image.open(tmp_path / "rig" / "images" / "000000.png"))
    live = monitor.frame(raw, drive[0].points[:, :3])
    assert cascade.crop is not None  # so the crop comes after the undistortion here too
    folder = OwnRigFolder(tmp_path / "rig", crop=cascade.crop)[0]
    np.testing.assert_array_equal(live.image, folder.image)
    np.testing.assert_array_equal(live.K, folder.K)


def test_written_coefficients_read_back_as_numbers_regression(drive: KittiRawDrive, tmp_path: Path) -> None:
    # repr(1e-05) is "1e-05", which YAML 1.1 (PyYAML) reads as text: a calibration regnet wrote was unreadable
    lens = Distortion("plumb_bob", (-0.2, 0.05, 1e-05, 0.0005, -3e-07))
    T = drive.T_cam_velo.copy()
    T[1, 3] = 2e-05
    path = write_rig_calib(tmp_path / "calib.yaml", drive.K, T, drive.image_size, lens)
    calib = read_rig_calib(path)
    assert calib.distortion == lens and calib.T_cam_velo[1, 3] == 2e-05
    path.write_text(path.read_text().replace("1.0e-05", "1e-5"))  # as a person types it
    with pytest.raises(DataError, match=r"distortion must be a list of finite numbers, got .*'1e-5'"):
        read_rig_calib(path)
    path.write_text(path.read_text().replace("2.0e-05", "2e-5"))
    with pytest.raises(DataError, match=r"T_cam_velo: expected numbers, got '2e-5' \(str\); YAML reads 2e-5 as text: "
                                        r"write it as 2.0e-05"):
        read_rig_calib(path)


def test_a_distortion_made_in_code_is_checked_as_one_read_from_a_file() -> None:
    with pytest.raises(DataError, match="OnlineMonitor: the plumb_bob model takes 4 or 5 distortion coefficients"):
        Undistorter(K, Distortion("plumb_bob", (0.1, 0.0, 0.0)), SIZE, "OnlineMonitor")
    with pytest.raises(DataError, match="calib.yaml: distortion: distortion must be a list of finite numbers"):
        write_rig_calib("calib.yaml", K, np.eye(4), SIZE, Distortion("plumb_bob", (np.inf, 0.0, 0.0, 0.0)))
    with pytest.raises(DataError, match=r"x: the plumb_bob model takes 4 or 5 distortion coefficients, got 8 \(the "
                                        r"rational_polynomial model takes 8: give distortion_model\)"):
        Distortion.parse("plumb_bob", [0.0] * 8, "x")
    with pytest.raises(DataError, match="x: distortion_model must be one of .*, got \\['plumb_bob'\\]"):
        Distortion.parse(["plumb_bob"], [0.0] * 4, "x")
    # a YAML true is not the number 1 (found by mutation testing: the bool check could go without a failing test)
    with pytest.raises(DataError, match=r"x: distortion must be a list of finite numbers, got \[True, 0.0, 0.0, 0.0\]"):
        Distortion.parse("plumb_bob", [True, 0.0, 0.0, 0.0], "x")


def test_the_docs_ros_calibration_snippet_writes_the_rigs_calib(drive: KittiRawDrive, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/own_rig.md "From a ROS bag", step 4, run on a camera_calibration ost.yaml."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "own_rig.md").read_text()
    snippet = text.split("### From a ROS bag", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    lens = LENSES["plumb_bob"]
    (tmp_path / "ost.yaml").write_text(yaml.safe_dump({
        "image_width": 1242, "image_height": 375, "camera_name": "narrow_stereo",
        "camera_matrix": {"rows": 3, "cols": 3, "data": drive.K.ravel().tolist()},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": list(lens.coefficients)},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
        "projection_matrix": {"rows": 3, "cols": 4, "data": np.c_[drive.K, np.zeros(3)].ravel().tolist()}}))
    np.savetxt(tmp_path / "T_cam_velo.txt", drive.T_cam_velo)
    (tmp_path / "my_rig").mkdir()
    monkeypatch.chdir(tmp_path)
    exec(compile(snippet, "docs/own_rig.md", "exec"), {})
    calib = read_rig_calib(tmp_path / "my_rig" / "calib.yaml")
    np.testing.assert_array_equal(calib.K, drive.K)
    np.testing.assert_allclose(calib.T_cam_velo, drive.T_cam_velo, atol=1e-15)
    assert calib.image_size == (375, 1242) and calib.distortion == lens
