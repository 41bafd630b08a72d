"""The DataModule: fresh φ per training sample, fixed and reproducible validation perturbations."""

from __future__ import annotations

import logging
import math
import shutil
import warnings
from pathlib import Path
from types import SimpleNamespace

import cv2
import lightning as L
import numpy as np
import pytest
import torch

from regnet_pl.data.datamodule import CalibrationDataModule, resolve_drives, scale_intrinsics
from regnet_pl.data.decalibration import (
    fixed_decalibrations,
    read_perturbations,
    sample_decalibration,
    write_perturbations,
)
from regnet_pl.data.frame import DataError
from regnet_pl.data.rig import open_source
from regnet_pl.geometry import decode, se3_inverse, se3_to_params
from regnet_pl.projection import project_inverse_depth, project_points

DRIVE = "2011_09_26/2011_09_26_drive_unknown_sync"


def make_dm(root, **kw) -> CalibrationDataModule:
    args = dict(root=str(root), train=[DRIVE], val=[DRIVE], test=[DRIVE], crop=(370, 1224), scale=0.25,
                densify_kernel=3, normalization_samples=4, max_rotation_deg=10.0, max_translation_m=0.5)
    return CalibrationDataModule(**(args | kw))


def test_batch_contents_on_real_sample(kitti_sample_root):
    dm = make_dm(kitti_sample_root, batch_size=2)
    dm.setup("fit")
    assert dm.input_size == (92, 306)
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (2, 3, 92, 306) and batch["image"].dtype == torch.float32
    assert 0.0 <= batch["image"].min() and batch["image"].max() <= 1.0
    assert batch["depth"].shape == (2, 1, 92, 306)
    assert (batch["depth"] > 0).float().mean() > 0.05  # densified, not empty
    assert batch["target"].shape == (2, 8)
    # the target decodes to the φ that produced H_init = H_gt · φ
    phi = decode(batch["target"].double(), "dual_quaternion", 10.0, 0.5, 100.0)
    torch.testing.assert_close(phi, batch["phi"], atol=1e-5, rtol=0)
    torch.testing.assert_close(batch["T_gt"] @ batch["phi"], batch["T_init"], atol=1e-12, rtol=0)
    params = se3_to_params(batch["phi"])
    assert params[:, :3].abs().max() <= math.radians(10.0) and params[:, 3:].abs().max() <= 0.5
    assert len(batch["frame_id"]) == 2


def test_depth_is_projection_with_the_decalibrated_transform(kitti_sample_root):
    dm = make_dm(kitti_sample_root, densify_kernel=1)
    dm.setup("fit")
    sample = dm.datasets["train"][0]
    frame = dm.datasets["train"].frame(0)
    uv, z = project_points(torch.from_numpy(frame.points[:, :3]).double(), sample["K"], sample["T_init"])
    col, row = torch.floor(uv[:, 0] + 0.5).long(), torch.floor(uv[:, 1] + 0.5).long()
    ok = (z >= 1.0) & (col >= 0) & (col < 306) & (row >= 0) & (row < 92)
    depth = sample["depth"][0]
    # every projected point's pixel holds at least its inverse depth (z-buffer keeps the nearest)
    assert (depth[row[ok], col[ok]] >= (1.0 / z[ok]).float() - 1e-6).all()
    assert (depth > 0).sum() <= ok.sum()


def test_fresh_decalibration_every_access(kitti_sample_root):
    dm = make_dm(kitti_sample_root)
    dm.setup("fit")
    a, b = dm.datasets["train"][0]["phi"], dm.datasets["train"][0]["phi"]
    assert not torch.allclose(a, b)


def test_validation_perturbations_fixed_and_written(kitti_sample_root, tmp_path):
    csv = tmp_path / "val.csv"
    dm = make_dm(kitti_sample_root, val_perturbations=str(csv))
    dm.setup("fit")
    first = [dm.datasets["val"][i]["phi"] for i in range(3)]
    again = [dm.datasets["val"][i]["phi"] for i in range(3)]
    for x, y in zip(first, again, strict=True):
        torch.testing.assert_close(x, y, atol=0, rtol=0)
    assert csv.is_file()
    phis = read_perturbations(csv)
    assert len(phis) == len(dm.datasets["val"])
    # a second data module (another run) reads the same file and gets the same perturbations
    dm2 = make_dm(kitti_sample_root, val_perturbations=str(csv), seed=123)
    dm2.setup("validate")
    torch.testing.assert_close(dm2.datasets["val"][2]["phi"], phis[2], atol=0, rtol=0)


def test_normalization_statistics(kitti_sample_root):
    """The means over the 4 training samples the seed picks, as training draws them: each frame's camera image
    as recorded (no photometric jitter, though training jitters), RGB order, at network size; its inverse
    depth under the decalibration the training generator draws first, densified. Computed here from the
    frames."""
    dm = make_dm(kitti_sample_root, photometric=1.0)
    dm.setup("fit")
    norm = dm.normalization
    source = open_source(kitti_sample_root / DRIVE, crop=(370, 1224))
    picks = np.random.default_rng(0).choice(len(source), size=4, replace=False)  # seed 0, 4 samples
    generator = torch.Generator().manual_seed(0)  # the training φ stream of seed 0, from its start
    rgb, depth = [], []
    for i in picks:
        frame = source[int(i)]
        phi = sample_decalibration(1, 10.0, 0.5, generator=generator)[0]
        image = cv2.resize(frame.image, (306, 92), interpolation=cv2.INTER_AREA).astype(np.float64) / 255.0
        rgb.append(image.reshape(-1, 3).mean(axis=0))
        K = torch.from_numpy(scale_intrinsics(frame.K, 0.25, frame.image_size))
        sparse = project_inverse_depth(torch.from_numpy(frame.points[:, :3]), K,
                                       torch.from_numpy(frame.T_cam_velo) @ phi, (92, 306), min_depth=1.0)
        dense = torch.nn.functional.max_pool2d(sparse.double()[None, None], 3, stride=1, padding=1)
        depth.append(float(dense.mean()))
    np.testing.assert_allclose(norm["rgb_mean"], np.mean(rgb, axis=0), atol=1e-6, rtol=0)
    assert norm["depth_mean"] == pytest.approx([np.mean(depth)], abs=1e-6)
    # the statistics leave the training draws as they were: the first sample gets the first φ
    torch.testing.assert_close(dm.datasets["train"].draw(0)["phi"],
                               sample_decalibration(1, 10.0, 0.5, generator=torch.Generator().manual_seed(0))[0],
                               atol=0, rtol=0)


def test_scale_intrinsics_maps_pixel_centres():
    K = np.array([[700.0, 0, 600.0], [0, 700.0, 180.0], [0, 0, 1]])
    Ks = scale_intrinsics(K, 0.5, (370, 1224))
    # pixel centre 1 at full size (covering [0.5, 1.5]) lies at 0.25 in the half-size image
    p = np.array([1.0, 1.0, 1.0])
    full = np.linalg.inv(K) @ p
    assert np.allclose((Ks @ full)[:2], [0.25, 0.25])


@pytest.mark.parametrize("scale", [0.25, 0.2, 0.5])
def test_scale_intrinsics_follows_the_rounded_resize_regression(scale):
    """cpu_small's 370 rows at 0.25 become 92 (0.2486 of them): K scaled by 0.25 put the bottom rows' depth half
    a network pixel below the image content. A blob's centroid after cv2's INTER_AREA resize must lie where
    the scaled K maps its full-size centroid."""
    import cv2

    H, W = 370, 1224
    K = np.array([[707.0, 0, 601.9], [0, 707.0, 180.5], [0, 0, 1]])
    Ks = scale_intrinsics(K, scale, (H, W))
    h, w = round(H * scale), round(W * scale)
    rows, cols = np.mgrid[:H, :W]
    small_rows, small_cols = np.mgrid[:h, :w]
    for v, u in ((340.3, 1190.7), (30.2, 25.5), (185.0, 600.4)):
        # a smooth blob (σ 6 px, so that no resampling block holds it whole), centred at (u, v)
        img = np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * 6.0**2)).astype(np.float32)
        small = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        measured = np.array([(small_cols * small).sum(), (small_rows * small).sum()]) / small.sum()
        ray = np.linalg.inv(K) @ np.array([u, v, 1.0])
        assert np.abs((Ks @ ray)[:2] - measured).max() < 0.01  # K scaled by 0.25: 0.45 px off at v = 340


def test_split_file_fills_entries(tmp_path, kitti_sample_root):
    split = tmp_path / "split.yaml"
    split.write_text('train: [{date: "2011_09_26", drives: ["unknown"]}]\n')
    dm = CalibrationDataModule(root=str(kitti_sample_root), split=str(split), crop=(370, 1224), scale=0.25,
                               normalization_samples=2)
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 10


@pytest.mark.parametrize("kw,key", [
    ({"representation": "euler_zyx"}, "unknown representation"),
    ({"max_translation_m": -1.0}, "max_translation_m"),
    ({"f": 0.0}, "f must be"),
    ({"scale": 0.0}, "data.scale"),
    ({"densify_kernel": 4}, "data.densify_kernel"),
    ({"batch_size": 0}, "data.batch_size"),
    ({"crop": (10,)}, "data.crop"),
    ({"photometric": -0.1}, "data.photometric"),
    ({"photometric": 2.5}, "data.photometric"),
    ({"seed": -1}, r"data.seed must be in \[0, 2\*\*63\), got -1"),  # regression: numpy's message, after loading
])
def test_bad_values_name_the_key(tmp_path, kw, key):
    with pytest.raises(ValueError, match=key):
        CalibrationDataModule(root=str(tmp_path), train=["x"], **kw)


def test_missing_drive_folder(tmp_path):
    dm = CalibrationDataModule(root=str(tmp_path), train=["2011_09_26/nothing_*"])
    with pytest.raises(DataError, match="no folder matches"):
        dm.setup("fit")


def test_every_missing_drive_is_named_with_what_the_root_holds_regression(tmp_path, tiny_synthetic_root):
    """conf/kitti_paper.yaml on a folder with one drive named only the first of its 43 missing drives."""
    shutil.copytree(tiny_synthetic_root, tmp_path / "raw")
    drives = [f"2011_09_26/2011_09_26_drive_{n:04d}_sync" for n in range(1, 9)]
    dm = CalibrationDataModule(root=str(tmp_path / "raw"), train=drives, val=drives[:1])
    with pytest.raises(DataError) as err:
        dm.setup("fit")
    assert str(err.value) == (
        f"{tmp_path / 'raw'}: 6 of the 8 data.train folders are missing: "
        + ", ".join(drives[2:7]) + f" and 1 more; {tmp_path / 'raw'} holds " + ", ".join(drives[:2]))
    dm = CalibrationDataModule(root=str(tmp_path / "raw"), train=drives[:1], val=drives[3:4])
    with pytest.raises(DataError, match=rf"^{tmp_path / 'raw' / drives[3]}: missing folder \(data.val\); "):
        dm.setup("fit")
    dm = CalibrationDataModule(root=str(tmp_path / "nope"), train=drives[:1])
    with pytest.raises(DataError, match=r"nope: missing folder \(the root of the data.train folders\)$"):
        dm.setup("fit")
    # folders given on the command line (`regnet evaluate --data`), from the working directory
    with pytest.raises(DataError, match=r"^all 2 --data folders are missing: nope_a, nope_b$"):
        resolve_drives(".", ["nope_a", "nope_b"], "--data")


def test_a_truncated_scan_stops_training_before_the_first_step_regression(tmp_path, tiny_synthetic_root):
    # it was met only when a DataLoader worker read it, after the first batches
    shutil.copytree(tiny_synthetic_root / "2011_09_26", tmp_path / "2011_09_26")
    scan = tmp_path / "2011_09_26/2011_09_26_drive_0002_sync/velodyne_points/data/0000000002.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    dm = CalibrationDataModule(root=str(tmp_path), train=["2011_09_26/2011_09_26_drive_0001_sync"],
                               val=["2011_09_26/2011_09_26_drive_0002_sync"], crop=(370, 1224), scale=0.25)
    with pytest.raises(DataError, match=rf"{scan}: size \d+ bytes is not a multiple of 16"):
        dm.setup("fit")


def test_an_image_of_another_size_stops_training_before_the_first_step_regression(tmp_path, tiny_synthetic_root):
    # one resized image of an own rig was met only when an epoch read it, steps (or hours) into training
    from PIL import Image

    shutil.copytree(tiny_synthetic_root / "2011_09_26", tmp_path / "2011_09_26")
    image = tmp_path / "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000002.png"
    with Image.open(image) as im:
        im.resize((1280, 384)).save(image)
    dm = CalibrationDataModule(root=str(tmp_path), train=["2011_09_26/2011_09_26_drive_0001_sync"],
                               val=["2011_09_26/2011_09_26_drive_0002_sync"], crop=(370, 1224), scale=0.25)
    with pytest.raises(DataError, match=rf"{image}: image is 384x1280 \(height x width\) but .*calib_cam_to_cam.txt "
                                        r"\(S_rect_02\) says 375x1242"):
        dm.setup("fit")


@pytest.mark.filterwarnings("ignore:data.val shares")
def test_without_a_crop_the_images_keep_their_size_and_two_sizes_are_one_line_regression(tmp_path, capsys):
    """data.crop: null (its default) ended in an AttributeError inside jsonargparse, and drives of two sizes in
    torch's collate."""
    from regnet_pl.data.synthetic import generate

    generate(tmp_path, drives=2, frames=2, seed=0, rig="random", progress=False)  # 397x1258 and 390x1289
    one, two = "2011_09_26/2011_09_26_drive_0001_sync", "2011_09_27/2011_09_27_drive_0002_sync"
    dm = CalibrationDataModule(root=str(tmp_path), train=[one], val=[one], scale=0.25, normalization_samples=2)
    dm.setup("fit")
    assert dm.input_size == (99, 314)  # round(397 / 4), round(1258 / 4)
    assert next(iter(dm.train_dataloader()))["image"].shape[-2:] == (99, 314)
    dm = CalibrationDataModule(root=str(tmp_path), train=[one], val=[two], scale=0.25)
    with pytest.raises(DataError) as err:
        dm.setup("fit")
    assert str(err.value) == (
        f"data.crop is not set, so the images keep their sizes, but {tmp_path / one} has 397x1258 and "
        f"{tmp_path / two} 390x1289 (height x width): set data.crop to one size they all hold, e.g. [390, 1258]")


def test_training_warns_of_a_T_cam_velo_given_camera_to_lidar(kitti_sample_with_T):
    """Training takes T_cam_velo as the truth; an inverted one would be learnt without a word."""
    drive = kitti_sample_with_T(np.linalg.inv)
    dm = CalibrationDataModule(root=str(drive.parents[1]), train=[drive.relative_to(drive.parents[1])],
                               crop=(370, 1224))
    with pytest.warns(UserWarning, match=r"calib_velo_to_cam.txt: T_cam_velo rolls the camera 90° about its optical "
                                         r"axis with the LiDAR upright .*: is T_cam_velo LiDAR → camera"):
        dm.sources("train")


def test_empty_split_is_a_clear_error(tmp_path):
    dm = CalibrationDataModule(root=str(tmp_path))
    with pytest.raises(ValueError, match="data.train is empty"):
        dm.setup("fit")


def test_synthetic_drives_load_through_the_same_path(tiny_synthetic_root):
    dm = CalibrationDataModule(root=str(tiny_synthetic_root), train=["2011_09_26/*_sync"], crop=(370, 1224),
                               scale=0.25, normalization_samples=2)
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 6
    sample = dm.datasets["train"][5]
    assert sample["depth"].shape == (1, 92, 306)
    # calib files hold R to ~1e-8 (like KITTI), so the closed-form inverse is exact only to that
    torch.testing.assert_close(se3_inverse(sample["T_gt"]) @ sample["T_init"], sample["phi"], atol=1e-6, rtol=0)


@pytest.mark.parametrize("cache", [False, True])
def test_validation_samples_carry_another_frames_image_when_asked(tiny_synthetic_root, cache):
    dm = CalibrationDataModule(root=str(tiny_synthetic_root), train=["2011_09_26/2011_09_26_drive_0001_sync"],
                               val=["2011_09_26/*_sync"], crop=(370, 1224), scale=0.25, normalization_samples=2,
                               cache_frames=cache, val_swap_images=True)
    dm.setup("fit")
    val = dm.datasets["val"]
    assert "image_swapped" not in dm.datasets["train"][0]
    # two drives of 3 frames: each frame gets the image of the frame half its own drive away
    for i, partner in enumerate([1, 2, 0, 4, 5, 3]):
        sample = val[i]
        assert torch.equal(sample["image_swapped"], val[partner]["image"])
        assert not torch.equal(sample["image_swapped"], sample["image"])


def test_swapped_images_need_two_frames_per_validation_drive(tmp_path, tiny_synthetic_root):
    from regnet_pl.data.synthetic import generate

    generate(tmp_path, drives=1, frames=1, seed=0, progress=False)
    dm = CalibrationDataModule(root=str(tiny_synthetic_root), train=["2011_09_26/2011_09_26_drive_0001_sync"],
                               val=[str(tmp_path / "2011_09_26/2011_09_26_drive_0001_sync")], crop=(370, 1224),
                               scale=0.25, normalization_samples=2, val_swap_images=True)
    with pytest.raises(DataError, match="2011_09_26_drive_0001.*data.val_swap_images.*at least 2 frames"):
        dm.setup("fit")


def test_perturbation_path_names_the_range_and_wrong_range_is_refused(kitti_sample_root, tmp_path):
    pattern = str(tmp_path / "val_{max_rotation_deg}deg_{max_translation_m}m.csv")
    dm = make_dm(kitti_sample_root, val_perturbations=pattern)  # 10° / 0.5 m
    dm.setup("validate")
    assert (tmp_path / "val_10deg_0.5m.csv").is_file()
    # regression: an expert of a smaller range must not validate on the larger range's draws
    wrong = make_dm(kitti_sample_root, val_perturbations=str(tmp_path / "val_10deg_0.5m.csv"),
                    max_rotation_deg=2.0, max_translation_m=0.2)
    with pytest.raises(DataError, match="exceed the expert's range"):
        wrong.setup("validate")


def test_a_new_perturbation_file_is_said_and_one_of_a_smaller_expert_warns_regression(kitti_sample_root, tmp_path,
                                                                                     caplog):
    """A misspelt data.val_perturbations validated on new draws without a word, and a ±2° file a 10° expert."""
    path = tmp_path / "val_typo.csv"
    with caplog.at_level(logging.INFO):
        make_dm(kitti_sample_root, val_perturbations=str(path)).setup("validate")
    n = len(read_perturbations(path))
    assert f"{path}: written, {n} val perturbations drawn from data.seed + 1 for ±10° / ±0.5 m" in caplog.text
    small = tmp_path / "val_2deg.csv"
    write_perturbations(small, fixed_decalibrations(n, 2.0, 0.2, seed=0))
    with pytest.warns(UserWarning, match=r"val_2deg.csv: its perturbations reach ±[0-9.]+° / ±[0-9.]+ m, under half "
                                         r"the expert's range ±10° / ±0.5 m"):
        make_dm(kitti_sample_root, val_perturbations=str(small)).setup("validate")


def test_perturbations_drawn_for_another_data_set_are_refused_and_root_keeps_them_apart_regression(
        kitti_sample_root, tmp_path):
    """conf/synthetic.yaml named data/synthetic/ for the draws whatever data.root was: experts on an own rig of 6
    frames wrote 6 draws there, and a later fit on data/synthetic's 40 frames cycled them without a word."""
    short = tmp_path / "val.csv"
    write_perturbations(short, fixed_decalibrations(2, 10.0, 0.5, seed=0))
    dm = make_dm(kitti_sample_root, val_perturbations=str(short))
    n = len(dm.sources("val")[0])
    with pytest.raises(DataError, match=rf"val.csv: 2 perturbations for the {n} val frames; it was drawn for "
                                        r"another data set \(put \{root\} in data.val_perturbations\)"):
        dm.setup("validate")
    dm = make_dm(kitti_sample_root, val_perturbations="{root}/val_{max_rotation_deg}deg.csv")
    assert dm.perturbation_file("val") == kitti_sample_root / "val_10deg.csv"


def test_photometric_jitter_changes_only_the_training_image(kitti_sample_root):
    plain, jittered = make_dm(kitti_sample_root), make_dm(kitti_sample_root, photometric=1.0)
    for dm in (plain, jittered):
        dm.setup("fit")
    # the jitter has its own generator: φ, the depth image and the mean adjustment stay those of the plain run
    assert jittered.normalization == plain.normalization
    for i in range(3):
        a, b = plain.datasets["train"][i], jittered.datasets["train"][i]
        torch.testing.assert_close(a["phi"], b["phi"], atol=0, rtol=0)
        torch.testing.assert_close(a["depth"], b["depth"], atol=0, rtol=0)
        assert a["image"].shape == b["image"].shape and not torch.equal(a["image"], b["image"])
        assert 0.0 <= b["image"].min() and b["image"].max() <= 1.0
    # validation images are never jittered
    torch.testing.assert_close(jittered.datasets["val"][0]["image"], plain.datasets["val"][0]["image"],
                               atol=0, rtol=0)


def test_photometric_jitter_is_reproducible_and_spares_the_cache(kitti_sample_root):
    runs = []
    for _ in range(2):
        dm = make_dm(kitti_sample_root, photometric=1.0, cache_frames=True)
        dm.setup("fit")
        data = dm.datasets["train"]
        runs.append([data[0]["image"] for _ in range(3)])
        # the cached image is still the recorded one after the jittered draws
        torch.testing.assert_close(data.cache[0][1], dm.inputs.image_tensor(data.frame(0)), atol=0, rtol=0)
    for a, b in zip(*runs, strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert not torch.equal(runs[0][0], runs[0][1])  # a new jitter on every access


def test_each_worker_reseeds_the_jitter_stream_too(kitti_sample_root):
    """_worker_init reseeds both generators: two workers draw different jitters (and φ), and the φ stream does not
    depend on the jitter's."""
    dm = make_dm(kitti_sample_root, photometric=1.0, cache_frames=True)
    dm.setup("fit")
    data = dm.datasets["train"]
    draws = []
    for seed in (11, 12, 11):
        data.reseed(seed)
        sample = data[0]
        draws.append((sample["phi"], sample["image"]))
    assert not torch.equal(draws[0][0], draws[1][0]) and not torch.equal(draws[0][1], draws[1][1])
    torch.testing.assert_close(draws[0][1], draws[2][1], atol=0, rtol=0)
    torch.testing.assert_close(draws[0][0], draws[2][0], atol=0, rtol=0)


def _phis(loader) -> dict[int, torch.Tensor]:
    """Frame index → the φ it was drawn with, over one epoch of ``loader`` (batch size 1)."""
    drawn = {}
    for (index, _), batch in zip(loader.sampler, loader, strict=True):
        drawn[index] = batch["phi"][0]
    return drawn


def test_ranks_draw_different_decalibrations_and_together_those_of_one_process_regression(kitti_sample_root):
    """Every DDP rank drew the same φ stream (seeded from data.seed alone), so a global batch of N ranks held only
    B distinct decalibrations."""
    one = make_dm(kitti_sample_root, batch_size=1, num_workers=0)
    one.setup("fit")
    alone = _phis(one.train_dataloader())
    shares = []
    for rank in (0, 1):
        dm = make_dm(kitti_sample_root, batch_size=1, num_workers=0)
        dm.trainer = _fake_trainer(2, rank, batches=0)
        dm.setup("fit")
        shares.append(_phis(dm.train_dataloader()))
    assert set(shares[0]).isdisjoint(shares[1]) and set(shares[0]) | set(shares[1]) == set(alone)
    for share in shares:
        for index, phi in share.items():
            torch.testing.assert_close(phi, alone[index], atol=0, rtol=0)
    assert len({tuple(p.flatten().tolist()) for p in alone.values()}) == len(alone)


def test_a_resumed_epoch_draws_what_the_uninterrupted_run_drew_regression(kitti_sample_root):
    """The φ stream restarted from data.seed at every setup, so a run resumed from a checkpoint replayed the first
    epoch's decalibrations instead of drawing new ones."""
    run = make_dm(kitti_sample_root, batch_size=1, num_workers=0)
    run.setup("fit")
    loader = run.train_dataloader()
    epochs = []
    for epoch in (0, 1):
        loader.sampler.set_epoch(epoch)
        epochs.append(_phis(loader))
    assert all(not torch.equal(epochs[0][i], epochs[1][i]) for i in epochs[0])
    resumed = make_dm(kitti_sample_root, batch_size=1, num_workers=0)
    resumed.setup("fit")
    loader = resumed.train_dataloader()
    loader.sampler.set_epoch(1)  # as Lightning does with the epoch restored from the checkpoint
    for index, phi in _phis(loader).items():
        torch.testing.assert_close(phi, epochs[1][index], atol=0, rtol=0)


def _fake_trainer(ranks: int, rank: int, batches: int) -> SimpleNamespace:
    progress = SimpleNamespace(current=SimpleNamespace(processed=batches))
    return SimpleNamespace(world_size=ranks, global_rank=rank,
                           fit_loop=SimpleNamespace(epoch_loop=SimpleNamespace(batch_progress=progress)))


def test_each_rank_goes_on_with_the_rest_of_its_share(kitti_sample_root):
    for rank in (0, 1, 2):
        dm = make_dm(kitti_sample_root, batch_size=1, num_workers=0)
        dm.trainer = _fake_trainer(3, rank, batches=2)
        dm.setup("fit")
        loader = dm.train_dataloader()
        loader.sampler.set_epoch(1)
        share = [index for index, _ in loader.sampler]
        state = loader.state_dict()
        assert state == {"epoch": 1, "batches": 2, "batch_size": 1, "ranks": 3}
        loader.load_state_dict(state)
        assert [index for index, _ in loader.sampler] == share[2:]


@pytest.mark.parametrize("change", [{"ranks": 2}, {"batch_size": 2}, None])
def test_a_resume_on_other_ranks_or_batches_or_without_loader_state_repeats_the_epoch_with_a_warning(
        kitti_sample_root, change):
    """Lightning's restored batch count stands for other frames then: skipping by it lost frames, and unequal
    shares on the ranks hung DDP (found by a review: 3 ranks resumed on 2)."""
    dm = make_dm(kitti_sample_root, batch_size=1, num_workers=0)
    dm.trainer = _fake_trainer(1, 0, batches=3)
    dm.setup("fit")
    loader = dm.train_dataloader()
    full = [tuple(p.flatten().tolist()) for p in _phis(loader).values()]
    if change is not None:
        loader.load_state_dict({"epoch": 0, "batches": 3, "batch_size": 1, "ranks": 1} | change)
    with pytest.warns(UserWarning, match="resumed inside epoch 0 after 3 batches, from a checkpoint without"):
        again = [tuple(b["phi"][0].flatten().tolist()) for b in loader]
    assert sorted(again) == sorted(full)  # the whole epoch


def test_the_training_loader_holds_lightnings_progress_and_skips_only_in_its_epoch(kitti_sample_root):
    dm = make_dm(kitti_sample_root, batch_size=2, num_workers=0)
    dm.trainer = _fake_trainer(2, 0, batches=3)
    dm.setup("fit")
    loader = dm.train_dataloader()
    loader.sampler.set_epoch(4)
    assert loader.state_dict() == {"epoch": 4, "batches": 3, "batch_size": 2, "ranks": 2}
    full = [index for index, _ in loader.sampler]
    assert len(full) == 5
    loader.load_state_dict({"epoch": 4, "batches": 1, "batch_size": 2, "ranks": 2})
    assert [index for index, _ in loader.sampler] == full[2:]
    assert [index for index, _ in loader.sampler] == full  # once only
    # saved after epoch 4's last batch, Lightning may train epoch 5 on the first iterator: all of it
    loader.load_state_dict({"epoch": 4, "batches": 3, "batch_size": 2, "ranks": 2})
    loader.sampler.set_epoch(5)
    assert len([index for index, _ in loader.sampler]) == 5


class _RecordBatches(L.LightningModule):
    """Trains nothing; records (epoch, φ translations) of every training batch it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[tuple[int, list[float]]] = []

    def training_step(self, batch, batch_idx):
        self.seen.append((self.current_epoch, batch["phi"][:, :3, 3].flatten().tolist()))
        return (self.w - 1).square().sum()

    def validation_step(self, batch, batch_idx) -> None:
        pass

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


@pytest.mark.parametrize(("step", "save", "workers"), [
    (7, "train_batch_end", 0), (7, "train_batch_end", 1), (10, "train_batch_end", 0), (5, "validation_end", 0),
], ids=["mid-epoch", "mid-epoch-worker", "last-batch", "last-batch-validation"])
def test_a_fit_resumed_inside_an_epoch_trains_on_the_batches_of_the_uninterrupted_one_regression(
        kitti_sample_root, tmp_path, step, save, workers):
    """The training loader had no state, so the rest of a resumed epoch replayed the epoch's first batches, and
    with workers those of epoch 0 (Lightning made the iterator before it set the sampler's epoch). 10 frames,
    batches of 2: 5 per epoch; saved at ``step`` in ``save``: inside epoch 1, after epoch 1's last batch, at
    the validation after epoch 0's last batch (Lightning's three ways of going on)."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    def fit(max_steps: int, ckpt_path: Path | None = None, **checkpoint) -> list:
        model = _RecordBatches()
        save_at = ModelCheckpoint(dirpath=tmp_path, save_top_k=-1, filename="{step}", **checkpoint)
        trainer = L.Trainer(max_steps=max_steps, logger=False, enable_progress_bar=False, enable_model_summary=False,
                            callbacks=[save_at], limit_val_batches=1, num_sanity_val_steps=0,
                            val_check_interval=step if save == "validation_end" else 100, check_val_every_n_epoch=None)
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message=".*your dataloader is not resumable")
            trainer.fit(model, make_dm(kitti_sample_root, batch_size=2, num_workers=workers), ckpt_path=ckpt_path)
        return model.seen

    checkpoint = {"every_n_train_steps": step} if save == "train_batch_end" else {}
    uninterrupted = fit(14, **checkpoint)
    resumed = fit(14, tmp_path / f"step={step}.ckpt")
    assert [epoch for epoch, _ in uninterrupted] == [0] * 5 + [1] * 5 + [2] * 4
    assert resumed == uninterrupted[step:]


def test_a_folder_listed_twice_is_read_once_regression(tmp_path):
    """`regnet evaluate --data $S $S` (or a glob and a folder it matches) counted the drive's frames twice in every
    mean and success rate, without a word."""

    for name in ("a_sync", "b_sync"):
        (tmp_path / name).mkdir()
    with pytest.warns(UserWarning, match=r"test: .*a_sync listed more than once; each folder is read once"):
        drives = resolve_drives(tmp_path, ["a_sync", "*_sync", "./a_sync"], key="test")
    assert drives == [tmp_path / "a_sync", tmp_path / "b_sync"]


def test_one_folder_given_as_a_str_is_that_folder_not_its_characters_regression(kitti_sample_root):
    """`CalibrationDataModule(train="2011_09_26/…_sync")` (Python, not the CLI's list) was read one character at a
    time: "15 of the 16 data.train folders are missing: 2, 0, 1, _, …"."""
    dm = make_dm(kitti_sample_root, train=DRIVE, val=DRIVE, test=DRIVE)
    assert [len(dm.sources(split)) for split in ("train", "val", "test")] == [1, 1, 1]


def test_folders_given_as_paths_leave_a_checkpoint_the_cascade_reads_regression(tiny_synthetic_root, tmp_path):
    """`CalibrationDataModule(root=Path(...), train=Path(...))` (Python; a PathLike folder is taken as one folder) kept
    the PosixPath objects in its hyperparameters: the fit's checkpoint then failed every weights-only load,
    `regnet evaluate --cascade` included ("Weights only load failed ... pathlib.PosixPath")."""
    from regnet_pl.cascade import Expert
    from regnet_pl.models.regnet import RegNet

    drive = Path("2011_09_26") / "2011_09_26_drive_0001_sync"
    dm = CalibrationDataModule(root=tiny_synthetic_root, train=drive, val=[drive], test=drive, crop=(370, 1224),
                               scale=0.2, normalization_samples=2)
    assert (dm.hparams["root"], dm.hparams["train"], dm.hparams["val"]) == (str(tiny_synthetic_root), str(drive),
                                                                             [str(drive)])
    trainer = L.Trainer(accelerator="cpu", max_steps=1, limit_val_batches=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(RegNet(input_size=dm.input_size, width=0.125), datamodule=dm)
    ckpt = tmp_path / "e.ckpt"
    trainer.save_checkpoint(ckpt)
    assert Expert.from_checkpoint(ckpt).input_size == dm.input_size


def test_drives_sharing_a_bad_calibration_file_are_warned_of_once_regression(kitti_sample_with_T):
    """The drives of a KITTI date share calib_velo_to_cam.txt: a T in cm gave the same warning once per drive (and
    again for the validation drives)."""
    drive = kitti_sample_with_T(lambda T: np.block([[T[:3, :3], 100 * T[:3, 3:]], [T[3:]]]))
    shutil.copytree(drive, drive.with_name("2011_09_26_drive_0002_sync"), symlinks=True)
    root = drive.parents[1]
    dm = CalibrationDataModule(root=str(root), train=["2011_09_26/*_sync"], val=["2011_09_26/*_sync"],
                               crop=(370, 1224))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert len(dm.sources("train")) == len(dm.sources("val")) == 2
    said = [str(w.message) for w in caught if "puts the camera" in str(w.message)]
    assert len(said) == 1 and said[0].startswith(f"{root / '2011_09_26' / 'calib_velo_to_cam.txt'}: "), said


def test_training_warns_of_a_T_cam_velo_in_centimetres_that_regnet_check_refuses_regression(kitti_sample_with_T):
    """A translation in cm (the camera 28.6 m from the LiDAR) is a problem for `regnet check` (exit 1) and a warning
    in calibrate and monitor, but training took it as the truth without a word."""
    drive = kitti_sample_with_T(lambda T: np.block([[T[:3, :3], 100 * T[:3, 3:]], [T[3:]]]))
    dm = CalibrationDataModule(root=str(drive.parents[1]), train=[drive.relative_to(drive.parents[1])],
                               crop=(370, 1224))
    with pytest.warns(UserWarning, match=r"calib_velo_to_cam.txt: T_cam_velo puts the camera 2\d\.\d\d m from the "
                                         r"LiDAR, expected at most 5 m .*is its translation in cm or mm\?.*regnet "
                                         r"check"):
        dm.sources("train")


# --- found by mutation testing: each of these could change without a failing test -------------------------------


def test_min_depth_drops_the_points_nearer_than_it(kitti_sample_root):
    """data.min_depth reaches the projection: at 8 m no pixel holds an inverse depth above 1/8 m⁻¹."""
    near, far = (make_dm(kitti_sample_root, densify_kernel=1, min_depth=d) for d in (1.0, 8.0))
    for dm in (near, far):
        dm.setup("fit")
    depth = [dm.datasets["train"].draw(0)["depth"] for dm in (near, far)]
    assert depth[0].max() > 0.2 and 0 < depth[1].max() <= 1 / 8 + 1e-6


def test_the_order_and_the_draws_follow_data_seed_and_the_epoch():
    """Every epoch is a new permutation, from seed + epoch, and every (seed, epoch, frame) its own draw: another
    data.seed is another order and other decalibrations, not the same run again."""
    from regnet_pl.data.datamodule import DrawSampler, draw_seed

    def epoch(seed: int, n: int) -> list[tuple[int, int]]:
        sampler = DrawSampler(list(range(20)), seed=seed)
        sampler.set_epoch(n)
        return list(sampler)

    a, b, c = epoch(0, 0), epoch(0, 1), epoch(1, 0)
    assert sorted(i for i, _ in a) == list(range(20)) and [i for i, _ in a] != list(range(20))
    assert [i for i, _ in a] != [i for i, _ in b] and [i for i, _ in a] != [i for i, _ in c]
    assert all(s == draw_seed(0, 0, i) for i, s in a) and all(s == draw_seed(1, 0, i) for i, s in c)
    draws = {draw_seed(seed, n, i) for seed in (0, 1) for n in (0, 1) for i in range(20)}
    assert len(draws) == 80


def test_only_perturbations_beyond_the_rotation_or_the_translation_range_are_refused(kitti_sample_root, tmp_path):
    """Each bound on its own, the rotation one in degrees: ±10° draws for a ±2° / ±0.5 m expert, ±0.5 m draws for a
    ±10° / ±0.2 m one."""
    n = 10
    for (rot, trans), expert in (((10.0, 0.2), (2.0, 0.5)), ((2.0, 0.5), (10.0, 0.2))):
        path = tmp_path / f"val_{rot:g}_{trans:g}.csv"
        write_perturbations(path, fixed_decalibrations(n, rot, trans, seed=0))
        dm = make_dm(kitti_sample_root, val_perturbations=str(path), max_rotation_deg=expert[0],
                     max_translation_m=expert[1])
        with pytest.raises(DataError, match=rf"{path.name}: perturbations exceed the expert's range"):
            dm.setup("validate")


def test_a_perturbation_file_of_the_experts_range_is_read_without_a_warning(kitti_sample_root, tmp_path):
    path = tmp_path / "val.csv"
    write_perturbations(path, fixed_decalibrations(10, 10.0, 0.5, seed=3))
    dm = make_dm(kitti_sample_root, val_perturbations=str(path))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*under half the expert's range")
        dm.setup("validate")
    torch.testing.assert_close(dm.datasets["val"][4]["phi"], read_perturbations(path)[4], atol=0, rtol=0)


def test_validation_and_test_draw_from_data_seed_plus_one_and_two(kitti_sample_root):
    """Without CSVs the fixed φ come from data.seed + 1 (val) and + 2 (test): two splits, two sets of draws, and
    another data.seed other ones."""
    dm = make_dm(kitti_sample_root, seed=5)
    dm.setup(None)
    for split, offset in (("val", 1), ("test", 2)):
        expected = fixed_decalibrations(10, 10.0, 0.5, seed=5 + offset)
        torch.testing.assert_close(torch.stack([dm.datasets[split][i]["phi"] for i in range(10)]), expected,
                                   atol=0, rtol=0)


def test_more_normalization_samples_than_frames_use_every_frame(kitti_sample_root):
    dm = make_dm(kitti_sample_root, normalization_samples=64)  # 10 frames
    dm.setup("fit")
    every = make_dm(kitti_sample_root, normalization_samples=10)
    every.setup("fit")
    assert dm.normalization == every.normalization


def test_validation_on_ranks_loads_every_frame_once(kitti_sample_root):
    """10 frames on 3 ranks: DistributedSampler would pad to 12, counting two frames twice in the metrics."""
    shares = []
    for rank in range(3):
        dm = make_dm(kitti_sample_root)
        dm.trainer = _fake_trainer(3, rank, batches=0)
        dm.setup("validate")
        shares += list(dm.val_dataloader().sampler)
    assert sorted(shares) == list(range(10))


def test_persistent_workers_without_workers_is_not_an_error(kitti_sample_root):
    dm = make_dm(kitti_sample_root, persistent_workers=True, num_workers=0)
    dm.setup("fit")
    assert dm.train_dataloader().persistent_workers is False


def test_only_validation_samples_carry_the_swapped_image(tiny_synthetic_root):
    drives = ["2011_09_26/*_sync"]
    dm = CalibrationDataModule(root=str(tiny_synthetic_root), train=drives, val=drives, test=drives, crop=(370, 1224),
                               scale=0.25, normalization_samples=2, val_swap_images=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dm.setup(None)
    assert "image_swapped" in dm.datasets["val"][0] and "image_swapped" not in dm.datasets["test"][0]


def test_val_and_test_drives_shared_with_training_are_warned_of(tiny_synthetic_root):
    one, two = "2011_09_26/2011_09_26_drive_0001_sync", "2011_09_26/2011_09_26_drive_0002_sync"
    kw = dict(root=str(tiny_synthetic_root), crop=(370, 1224), scale=0.25, normalization_samples=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        CalibrationDataModule(train=[one], val=[one, two], test=[one], **kw).setup("fit")
    said = [str(w.message) for w in caught if "drive(s) with data.train" in str(w.message)]
    assert len(said) == 2 and said[0].startswith("data.val shares 1 drive(s)") and said[1].startswith("data.test")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*drive\\(s\\) with data.train")
        CalibrationDataModule(train=[one], val=[two], test=[two], **kw).setup("fit")


def test_a_split_file_fills_only_the_entries_left_empty(tmp_path, kitti_sample_root):
    split = tmp_path / "split.yaml"
    split.write_text('train: [{date: "2011_09_26", drives: ["0001"]}]\nval: [{date: "2011_09_26", drives: ["0005"]}]\n')
    dm = CalibrationDataModule(root=str(kitti_sample_root), split=str(split), train=[DRIVE])
    assert dm.entries == {"train": [DRIVE], "val": ["2011_09_26/2011_09_26_drive_0005_sync"], "test": []}


@pytest.mark.parametrize("kw,key", [
    ({"num_workers": -1}, "data.num_workers must be >= 0"),
    ({"min_depth": 0.0}, "data.min_depth must be > 0"),
    ({"crop": (0, 1224)}, "data.crop must be"),
    ({"normalization_samples": 0}, "data.normalization_samples must be >= 1"),
    ({"scale": 4.5}, r"data.scale must be in \(0, 4\]"),
    ({"densify_kernel": -1}, "data.densify_kernel must be a positive odd number"),
])
def test_more_bad_values_name_the_key(tmp_path, kw, key):
    with pytest.raises(ValueError, match=key):
        CalibrationDataModule(root=str(tmp_path), train=["x"], **kw)


def test_the_jitter_stream_is_not_the_decalibration_stream(kitti_sample_root):
    """Seeded alike, the jitter's ten uniforms would be φ's: a sample's contrast and white balance would follow its
    decalibration."""
    dm = make_dm(kitti_sample_root, photometric=1.0)
    dm.setup("fit")
    data = dm.datasets["train"]
    for seed in (0, 11, 2**40):
        data.reseed(seed)
        phi_uniforms = torch.rand(10, generator=data.generator)
        assert not torch.equal(phi_uniforms, torch.rand(10, generator=data.jitter_generator))


def test_a_restored_loader_state_serves_one_iteration_only(kitti_sample_root):
    """The state restores the epoch it was saved in; a later iteration that Lightning starts inside an epoch
    without one (a resume from a checkpoint without the state) warns again."""
    dm = make_dm(kitti_sample_root, batch_size=1, num_workers=0)
    dm.trainer = _fake_trainer(1, 0, batches=3)
    dm.setup("fit")
    loader = dm.train_dataloader()
    loader.load_state_dict({"epoch": 0, "batches": 3, "batch_size": 1, "ranks": 1})
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="resumed inside epoch")
        assert len(list(loader)) == 7
    with pytest.warns(UserWarning, match="resumed inside epoch 0 after 3 batches, from a checkpoint without"):
        assert len(list(loader)) == 10


def test_perturbations_just_beyond_the_range_are_refused_and_at_it_accepted(kitti_sample_root, tmp_path):
    """The bound's tolerance is for rounding only: 10.1° (0.0017 rad over) is beyond a ±10° expert's range."""
    from regnet_pl.geometry import params_to_se3

    for roll_deg, refused in ((10.0, False), (10.1, True)):
        params = torch.zeros(10, 6, dtype=torch.float64)
        params[0, 0], params[1, 3] = math.radians(roll_deg), 0.5
        path = tmp_path / f"val_{roll_deg:g}.csv"
        write_perturbations(path, params_to_se3(params))
        dm = make_dm(kitti_sample_root, val_perturbations=str(path))
        if refused:
            with pytest.raises(DataError, match="exceed the expert's range"):
                dm.setup("validate")
        else:
            dm.setup("validate")


def test_the_training_generator_follows_data_seed(kitti_sample_root):
    """dataset[i] (and the normalization's draws) come from the generator seeded with data.seed."""
    dm = make_dm(kitti_sample_root, seed=7)
    dm.setup("fit")
    expected = sample_decalibration(1, 10.0, 0.5, generator=torch.Generator().manual_seed(7))[0]
    torch.testing.assert_close(dm.datasets["train"].draw(0)["phi"], expected, atol=0, rtol=0)
