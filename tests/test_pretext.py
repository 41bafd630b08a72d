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


# ------------------------------------------------- oracles that mutation testing showed missing


def test_masked_l1_is_the_mean_over_the_points_not_their_sum():
    """Mean |pred − target| over the pixels with a point, against a float64 sum / count."""
    gen = torch.Generator().manual_seed(0)
    target = torch.rand(2, 1, 5, 7, generator=gen, dtype=torch.float64)
    target[target < 0.4] = 0.0
    pred = torch.rand(2, 1, 5, 7, generator=gen, dtype=torch.float64)
    points = target > 0
    expected = ((pred - target).abs() * points).sum() / points.sum()
    assert 10 < int(points.sum()) < 70
    assert masked_l1(pred, target).item() == pytest.approx(expected.item(), rel=1e-12)


def _bilinear_matrix(n_out: int, n_in: int) -> torch.Tensor:
    """n_out × n_in float64 weights of a half-pixel-centre (align_corners=False) linear resampling."""
    m = torch.zeros(n_out, n_in, dtype=torch.float64)
    for i in range(n_out):
        src = max((i + 0.5) * n_in / n_out - 0.5, 0.0)
        lo = min(int(src), n_in - 1)
        hi = min(lo + 1, n_in - 1)
        frac = src - lo
        m[i, lo] += 1.0 - frac
        m[i, hi] += frac
    return m


def test_the_prediction_is_the_sum_of_each_blocks_head_upsampled_bilinearly_from_the_mean_adjusted_image():
    """forward against a hand oracle in float64: the image less rgb_mean through the stream, one 1×1 head per NiN
    block, each resampled to the input size with half-pixel centres, summed."""
    from regnet_pl.models.nin import NiNBlock

    torch.manual_seed(0)
    size = (74, 245)
    mean = (0.25, 0.5, 0.75)  # exact in the float32 buffer
    model = DepthPretext(size, width=0.125, rgb_mean=mean).double().eval()
    for head in model.heads:  # nonzero biases, so a head left out or added twice shows
        torch.nn.init.uniform_(head.bias, -1.0, 1.0)
    image = torch.rand(2, 3, *size, dtype=torch.float64)
    x = image - torch.tensor(mean, dtype=torch.float64).reshape(1, 3, 1, 1)
    expected = torch.zeros(2, 1, *size, dtype=torch.float64)
    heads = iter(model.heads)
    with torch.no_grad():
        for layer in model.rgb:
            x = layer(x)
            if isinstance(layer, NiNBlock):
                h = next(heads)(x)[:, 0]
                rows, cols = _bilinear_matrix(size[0], h.shape[-2]), _bilinear_matrix(size[1], h.shape[-1])
                expected[:, 0] += rows @ h @ cols.T
        got = model(image)
    assert got.shape == (2, 1, *size)
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)


def test_the_heads_are_drawn_without_the_relu_gain_and_every_bias_starts_at_zero():
    """kaiming: the stream's convolutions (a ReLU follows) N(0, 2/fan_in), the linear 1×1 heads N(0, 1/fan_in)."""
    torch.manual_seed(0)
    model = DepthPretext((74, 245), width=1.0)
    assert all(bool((m.bias == 0).all()) for m in model.modules() if isinstance(m, torch.nn.Conv2d))
    heads = torch.cat([h.weight.flatten() * h.weight[0].numel() ** 0.5 for h in model.heads])
    assert heads.numel() > 500 and 0.9 < heads.std().item() < 1.1
    conv = model.rgb[0].convs[1].weight
    assert 0.9 < (conv.std() * (conv[0].numel() / 2) ** 0.5).item() < 1.1


def test_the_optimizer_takes_the_learning_rate_given():
    model = DepthPretext((74, 245), width=0.125, lr=0.02)
    (group,) = model.configure_optimizers().param_groups
    assert group["lr"] == 0.02 and len(group["params"]) == len(list(model.parameters()))


def test_pretrain_uses_the_configs_data_and_model_settings_and_the_lr_it_records(tiny_synthetic_root, tmp_path,
                                                                                   monkeypatch):
    """data.densify_kernel / min_depth, model.init / width and --lr reach the data module and the network, and the
    written rgb_mean is the training frames' mean colour (float64 oracle over every frame)."""
    import functools

    import regnet_pl.pretext as pretext
    from regnet_pl.data.datamodule import CalibratedSamples

    made: dict[str, dict] = {}

    data_init = CalibrationDataModule.__init__

    @functools.wraps(data_init)  # the signature stays the module's: read_configs checks the keys by it
    def recording(self, **kwargs):
        made["data"] = kwargs
        data_init(self, **kwargs)

    class Pretext(DepthPretext):
        def __init__(self, *args, **kwargs):
            made["model"] = kwargs
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(CalibrationDataModule, "__init__", recording)
    monkeypatch.setattr(pretext, "DepthPretext", Pretext)
    config = _config(tmp_path, tiny_synthetic_root, densify_kernel=5, min_depth=2.5)
    raw = yaml.safe_load(config.read_text())
    raw["model"] |= {"init": "xavier", "width": 0.25}
    config.write_text(yaml.safe_dump(raw))
    out = tmp_path / "rgb.pt"
    assert main(["--config", str(config), "--out", str(out), "--steps", "1", "--batch-size", "2", "--workers", "0",
                 "--lr", "0.02", "--accelerator", "cpu", "--quiet"]) == 0
    assert (made["data"]["densify_kernel"], made["data"]["min_depth"]) == (5, 2.5)
    assert (made["model"]["init"], made["model"]["width"], made["model"]["lr"]) == ("xavier", 0.25, 0.02)
    saved = torch.load(out, weights_only=True)
    assert saved["pretext"]["lr"] == 0.02 and saved["width"] == 0.25
    dm = CalibrationDataModule(**{k: raw["data"][k] for k in pretext.DATA_KEYS if k in raw["data"]})
    train = CalibratedSamples(dm.sources("train"), dm.inputs, cache=False)
    assert 1 < len(train) <= 64  # every frame is in the mean
    expected = torch.stack([train[i]["image"].double().mean(dim=(1, 2)) for i in range(len(train))]).mean(0)
    assert saved["rgb_mean"] == pytest.approx(expected.tolist(), rel=1e-6)


def test_configs_merge_key_by_key_and_the_later_one_wins(tmp_path):
    """As `regnet fit --config A --config B`: B's data.scale replaces A's, A's other data keys stay."""
    from regnet_pl.pretext import read_configs

    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(yaml.safe_dump({"data": {"root": "x", "scale": 0.2}, "model": {"width": 0.125}}))
    b.write_text(yaml.safe_dump({"data": {"scale": 0.5}}))
    assert read_configs([a, b]) == {"data": {"root": "x", "scale": 0.5}, "model": {"width": 0.125}}


def test_pretrain_validates_every_val_every_steps(tiny_synthetic_root, tmp_path, monkeypatch):
    """--steps 4 --val-every 2: validations after steps 2 and 4 (the last of the weights written), no more."""
    seen = []
    monkeypatch.setattr(DepthPretext, "on_validation_epoch_start", lambda self: seen.append(self.global_step),
                        raising=False)
    assert main(["--config", str(_config(tmp_path, tiny_synthetic_root)), "--out", str(tmp_path / "w.pt"),
                 "--steps", "4", "--val-every", "2", "--batch-size", "2", "--workers", "0", "--accelerator", "cpu",
                 "--quiet"]) == 0
    assert seen == [2, 4]


@pytest.mark.parametrize(("extra", "message"), [(["--val-every", "0"], "--val-every must be >= 1, got 0"),
                                                (["--workers", "-1"], "--workers must be >= 0, got -1"),
                                                (["--batch-size", "0"], "--batch-size must be >= 1, got 0")])
def test_bad_schedule_and_loader_arguments_name_the_option(tiny_synthetic_root, tmp_path, extra, message):
    out = tmp_path / "x.pt"
    with pytest.raises(ValueError, match=re.escape(message)):
        main(["--config", str(_config(tmp_path, tiny_synthetic_root)), "--out", str(out), "--steps", "1", *extra])
    assert not out.exists()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"width": float("inf")}, "width must be a finite number > 0, got inf"),
    ({"width": float("nan")}, "width must be a finite number > 0, got nan"),
    ({"lr": 0.0}, "lr must be a finite number > 0, got 0.0"),
    ({"lr": float("inf")}, "lr must be a finite number > 0, got inf"),
    ({"init": "he"}, "init must be one of"),
])
def test_the_pretext_module_refuses_settings_it_cannot_train_with(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        DepthPretext((74, 245), **kwargs)


def test_every_parameter_gets_a_gradient_and_one_step_moves_it():
    """Every block's head and every stream conv take part in the loss; one left out would keep its start."""
    torch.manual_seed(0)
    model = DepthPretext((40, 120), width=0.125, lr=1e-2)
    image = torch.rand(2, 3, 40, 120, dtype=torch.float32)
    depth = torch.rand(2, 1, 40, 120) * (torch.rand(2, 1, 40, 120) > 0.7)
    optimizer = model.configure_optimizers()
    before = {k: v.detach().clone() for k, v in model.named_parameters()}
    masked_l1(model(image), depth).backward()
    assert [k for k, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)] == []
    optimizer.step()
    assert [k for k, p in model.named_parameters() if torch.equal(p.detach(), before[k])] == []
