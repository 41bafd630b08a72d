"""`regnet pretrain-rgb`: the masked loss, that the stream learns, the weights file a RegNet loads, bad input."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest
import torch
import yaml

from regnet_pl.data.datamodule import CalibrationDataModule
from regnet_pl.models import RegNet
from regnet_pl.models.nin import RegNetNetwork
from regnet_pl.pretext import DepthPretext, main, masked_l1

REPO = Path(__file__).resolve().parents[1]


def test_masked_l1_ignores_pixels_without_points():
    target = torch.zeros(1, 1, 2, 2)
    target[0, 0, 0, 0] = 0.5
    pred = torch.full((1, 1, 2, 2), 9.0)
    pred[0, 0, 0, 0] = 0.25
    assert masked_l1(pred, target).item() == pytest.approx(0.25)
    assert masked_l1(pred, torch.zeros_like(target)).item() == 0.0


def _config(tmp_path: Path, root: Path, **data) -> Path:
    smoke = yaml.safe_load((REPO / "conf" / "smoke.yaml").read_text())
    smoke["data"] |= {"root": str(root), **data}
    path = tmp_path / "pretext.yaml"
    path.write_text(yaml.safe_dump(smoke))
    return path


def test_the_stream_learns_the_depth_of_the_training_frames(tiny_synthetic_root):
    dm = CalibrationDataModule(root=str(tiny_synthetic_root), train=["2011_09_26/*_sync"], crop=(370, 1224),
                               scale=0.2, densify_kernel=3)
    from regnet_pl.data.datamodule import CalibratedSamples

    data = CalibratedSamples(dm.sources("train"), dm.inputs, cache=True)
    batch = torch.utils.data.default_collate([data[i] for i in range(len(data))])
    assert torch.equal(batch["phi"][0], torch.eye(4, dtype=torch.float64))
    torch.manual_seed(0)
    model = DepthPretext(dm.input_size, width=0.125, rgb_mean=batch["image"].mean(dim=(0, 2, 3)).tolist())
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = masked_l1(model(batch["image"]), batch["depth"]).item()
    for _ in range(40):
        loss = masked_l1(model(batch["image"]), batch["depth"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    # the mean inverse depth over the points is what a network that ignores the image can reach
    depth = batch["depth"]
    constant = masked_l1(torch.full_like(depth, depth[depth > 0].mean().item()), depth).item()
    assert loss.item() < 0.5 * min(before, constant)


def test_pretrain_writes_weights_a_regnet_loads_unchanged(tiny_synthetic_root, tmp_path, capsys):
    out = tmp_path / "rgb.pt"
    assert main(["--config", str(_config(tmp_path, tiny_synthetic_root)), "--out", str(out), "--steps", "3",
                 "--val-every", "2", "--batch-size", "2", "--workers", "0", "--accelerator", "cpu", "--quiet"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    saved = torch.load(out, weights_only=True)
    assert saved["input_convention"] == "rgb_01" and saved["width"] == 0.125 and len(saved["rgb_mean"]) == 3
    # what made them (regression: only the weights, so a file overwritten later went unnoticed)
    record = saved["pretext"]
    assert (record["steps"], record["batch_size"], record["seed"]) == (3, 2, 0) and "--out" in record["argv"]
    assert list(record["configs"].values()) == [hashlib.sha256((tmp_path / "pretext.yaml").read_bytes()).hexdigest()]
    assert set(record["metrics"]) == {"pretext/val_l1"} and record["provenance"]["git_commit"]
    model = RegNet(input_size=(74, 245), width=0.125, rgb_weights=str(out))
    # rgb_01: copied as they are, not flipped and scaled like the Caffe file
    assert torch.equal(model.network.rgb[0].convs[0].weight, saved["state_dict"]["conv1.weight"])
    assert torch.equal(model.network.rgb[4].convs[2].bias, saved["state_dict"]["cccp6.bias"])
    # regression: another width was told "NiN ImageNet weights need width=1" of a file that says its own width
    with pytest.raises(ValueError, match=r"rgb.pt: conv1.weight has shape .* \(the file was pretrained at width "
                                         r"0.125 \(model.width must match\)\)"):
        RegNet(input_size=(74, 245), width=0.25, rgb_weights=str(out))
    # regression: weights pretrained at one scale loaded into a fit at another without a word
    assert saved["input_size"] == [74, 245]
    with pytest.warns(UserWarning, match=r"rgb.pt: pretrained on a 74×245 input .*, this network takes 92×306"):
        RegNet(input_size=(92, 306), width=0.125, rgb_weights=str(out))


def test_photometric_jitter_is_said_to_be_ignored_not_dropped_silently(tiny_synthetic_root, tmp_path, capsys):
    out = tmp_path / "rgb.pt"
    assert main(["--config", str(_config(tmp_path, tiny_synthetic_root, photometric=1.0)), "--out", str(out),
                 "--steps", "1", "--batch-size", "2", "--workers", "0", "--accelerator", "cpu", "--quiet"]) == 0
    assert "data.photometric is ignored" in capsys.readouterr().err


def test_a_weights_file_with_an_unknown_input_convention_is_refused(tmp_path):
    net = RegNetNetwork(6, input_size=(74, 245), width=0.125)
    path = tmp_path / "odd.pt"
    torch.save({"state_dict": {}, "input_convention": "bgr"}, path)
    with pytest.raises(ValueError, match="odd.pt: input_convention must be one of"):
        net.load_rgb_weights(path)


def test_bad_arguments_name_what_is_wrong(tmp_path, tiny_synthetic_root):
    with pytest.raises(FileNotFoundError, match="missing.yaml: config not found"):
        main(["--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "x.pt")])
    with pytest.raises(ValueError, match="--steps must be >= 1, got 0"):
        main(["--config", str(_config(tmp_path, tiny_synthetic_root)), "--out", str(tmp_path / "x.pt"),
              "--steps", "0"])
    assert not (tmp_path / "x.pt").exists()


def test_bad_pretrain_arguments_and_configs_are_refused_before_training_regression(tiny_synthetic_root, tmp_path,
                                                                                  monkeypatch):
    """--out naming one of its --config files overwrote it with the weights; a misspelt data.scal trained at the
    default scale (only the experts' fit found it); --lr -1 and --seed -1 did not name the option."""
    config = _config(tmp_path, tiny_synthetic_root)
    monkeypatch.setattr(CalibrationDataModule, "sources", lambda *a: pytest.fail("the data were opened"))
    typo = tmp_path / "typo.yaml"
    typo.write_text("data:\n  scal: 0.5\n")
    for extra, message in [(["--out", str(config)], f"--out {config}: is the input file"),
                           (["--out", "w.pt", "--config", str(typo)], "typo.yaml: data.scal: RegNet's fit takes no "
                                                                     "such setting (did you mean data.scale?)"),
                           (["--out", "w.pt", "--lr", "-1"], "--lr must be a finite number > 0, got -1.0"),
                           (["--out", "w.pt", "--seed", "-1"], "--seed must be in [0, 2**32), got -1")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            main(["--config", str(config), *extra, "--steps", "1", "--quiet"])
    assert yaml.safe_load(config.read_text())["data"]["root"] == str(tiny_synthetic_root)


def test_the_reported_validation_error_is_of_the_weights_written_regression(tiny_synthetic_root, tmp_path,
                                                                            monkeypatch):
    """5 steps validated every 3 reported the step-3 validation beside the step-5 weights."""
    import lightning as L

    validations = []
    original = L.Trainer.validate
    monkeypatch.setattr(L.Trainer, "validate",
                        lambda self, *a, **k: validations.append(self.global_step) or original(self, *a, **k))
    assert main(["--config", str(_config(tmp_path, tiny_synthetic_root)), "--out", str(tmp_path / "w.pt"),
                 "--steps", "5", "--val-every", "3", "--batch-size", "2", "--workers", "0", "--accelerator", "cpu",
                 "--quiet"]) == 0
    assert validations == [5]


def test_out_over_a_training_drive_file_is_refused_before_training_regression(tiny_synthetic_root, tmp_path):
    """--out naming the training drives' calibration (or a frame) replaced it with the weights after training:
    the next fit read a zip archive as calib_velo_to_cam.txt. Only the --config files were protected."""
    import shutil

    root = tmp_path / "data"
    shutil.copytree(tiny_synthetic_root, root)  # a copy: the old code wrote into it
    config = _config(tmp_path, root)
    calib = root / "2011_09_26" / "calib_velo_to_cam.txt"
    frame = root / "2011_09_26" / "2011_09_26_drive_0001_sync" / "image_02" / "data" / "0000000000.png"
    before = {p: p.read_bytes() for p in (calib, frame)}
    for out, message in [(calib, f"--out {calib}: is the input file"),
                         (frame, f"--out {frame}: lies in the input folder")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            main(["--config", str(config), "--out", str(out), "--steps", "1", "--batch-size", "2", "--workers", "0",
                  "--accelerator", "cpu", "--quiet"])
    assert {p: p.read_bytes() for p in before} == before


def test_out_in_a_test_only_drive_is_refused_before_training_regression(tiny_synthetic_root, tmp_path):
    """--out naming a frame (or the calibration) of a drive only data.test lists replaced it with the weights after
    training: the next fit's test read a zip archive as an image. Only the train and val drives were protected."""
    import shutil

    root = tmp_path / "data"
    shutil.copytree(tiny_synthetic_root / "2011_09_26", root / "2011_09_26")
    # a test-only drive in a date folder of its own
    shutil.copytree(tiny_synthetic_root / "2011_09_26", root / "2011_09_28", ignore=shutil.ignore_patterns("*_0002_*"))
    (root / "2011_09_28" / "2011_09_26_drive_0001_sync").rename(root / "2011_09_28" / "2011_09_28_drive_0003_sync")
    config = _config(tmp_path, root, test=["2011_09_28/2011_09_28_drive_0003_sync", "2011_09_30/*_sync"])
    drive = root / "2011_09_28" / "2011_09_28_drive_0003_sync"
    calib = root / "2011_09_28" / "calib_velo_to_cam.txt"
    frame = drive / "image_02" / "data" / "0000000000.png"
    before = {p: p.read_bytes() for p in (calib, frame)}
    for out, message in [(calib, f"--out {calib}: is the input file"),
                         (frame, f"--out {frame}: lies in the input folder {drive}"),
                         (drive / "rgb.pt", f"--out {drive / 'rgb.pt'}: lies in the input folder {drive}")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            main(["--config", str(config), "--out", str(out), "--steps", "1", "--batch-size", "2", "--workers", "0",
                  "--accelerator", "cpu", "--quiet"])
    assert {p: p.read_bytes() for p in before} == before and not (drive / "rgb.pt").exists()
    # a test entry that matches nothing (2011_09_30) is the fit's to report: the pretext does not read it
    assert main(["--config", str(config), "--out", str(tmp_path / "rgb.pt"), "--steps", "1", "--batch-size", "2",
                 "--workers", "0", "--accelerator", "cpu", "--quiet"]) == 0


def test_out_over_a_perturbation_csv_is_refused_before_training_regression(tiny_synthetic_root, tmp_path):
    """--out naming data.val_perturbations (or test_perturbations, placeholders filled in as the fit fills them)
    replaced the CSV with the weights: every later fit of the config read a zip archive as its perturbations."""
    val, test = tmp_path / "val_2deg.csv", tmp_path / "test.csv"
    for path in (val, test):
        path.write_text("roll,pitch,yaw,x,y,z\n")
    config = _config(tmp_path, tiny_synthetic_root, max_rotation_deg=2.0, test_perturbations=str(test),
                     val_perturbations=str(tmp_path / "val_{max_rotation_deg}deg.csv"))
    for out in (val, test):
        with pytest.raises(ValueError, match=re.escape(f"--out {out}: is the input file")):
            main(["--config", str(config), "--out", str(out), "--steps", "1", "--batch-size", "2", "--workers", "0",
                  "--accelerator", "cpu", "--quiet"])
        assert out.read_text() == "roll,pitch,yaw,x,y,z\n"


def test_the_same_seed_gives_the_same_weights_whatever_the_workers_regression(tiny_synthetic_root, tmp_path):
    """--seed 0 gave other weights with --workers 0 than with --workers 1: from the second epoch on the shuffle
    took its order from the global RNG, which a new single-process loader iterator draws from every epoch and
    persistent workers only once."""
    config = _config(tmp_path, tiny_synthetic_root)
    weights = []
    for workers in ("0", "1"):
        out = tmp_path / f"w{workers}.pt"
        # 3 frames in batches of 2: 4 steps are 2 epochs
        assert main(["--config", str(config), "--out", str(out), "--steps", "4", "--val-every", "4", "--batch-size",
                     "2", "--workers", workers, "--accelerator", "cpu", "--quiet"]) == 0
        weights.append(torch.load(out, weights_only=True)["state_dict"])
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


@pytest.mark.parametrize("cache", [False, True])
def test_the_validation_frames_are_cached_as_data_cache_frames_says_regression(tiny_synthetic_root, tmp_path,
                                                                               monkeypatch, cache):
    """The validation set was always cached in memory, whatever data.cache_frames said (a fit honours it): a
    validation set of full-size drives held gigabytes."""
    import regnet_pl.pretext as pretext

    made = []
    original = pretext.CalibratedSamples

    def recording(sources, inputs, cache):
        made.append(cache)
        return original(sources, inputs, cache)

    monkeypatch.setattr(pretext, "CalibratedSamples", recording)
    config = _config(tmp_path, tiny_synthetic_root, cache_frames=cache)
    assert main(["--config", str(config), "--out", str(tmp_path / "rgb.pt"), "--steps", "1", "--batch-size", "2",
                 "--workers", "0", "--accelerator", "cpu", "--quiet"]) == 0
    assert made == [cache, cache]  # training, validation


def test_out_over_the_split_file_is_refused_before_training_regression(tiny_synthetic_root, tmp_path):
    """--out naming the configs' data.split file (read to find the drives, like the configs) replaced it with the
    weights after training: every later fit of those configs read a zip archive as the split."""
    split = tmp_path / "split.yaml"
    split.write_text(yaml.safe_dump({"root": str(tiny_synthetic_root),
                                     "train": [{"date": "2011_09_26", "drives": ["0001"]}],
                                     "val": [{"date": "2011_09_26", "drives": ["0002"]}]}))
    before = split.read_bytes()
    config = _config(tmp_path, tiny_synthetic_root, split=str(split))
    smoke = yaml.safe_load(config.read_text())
    for key in ("train", "val", "test"):
        del smoke["data"][key]
    config.write_text(yaml.safe_dump(smoke))
    with pytest.raises(ValueError, match=re.escape(f"--out {split}: is the input file")):
        main(["--config", str(config), "--out", str(split), "--steps", "1", "--batch-size", "2", "--workers", "0",
              "--accelerator", "cpu", "--quiet"])
    assert split.read_bytes() == before
