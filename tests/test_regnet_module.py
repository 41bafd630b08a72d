"""The RegNet LightningModule: hparam checks, mean adjustment, loss, overfit, logged names, checkpoints."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.nn import functional as F
from torch.utils.data import DataLoader, Dataset

from regnet_pl.geometry import check_rigid, encode, params_to_se3
from regnet_pl.metrics import METRIC_NAMES
from regnet_pl.models import RegNet, euclidean_loss
from regnet_pl.models.nin import CAFFE_RGB_LAYERS, NiNBlock
from regnet_pl.models.regnet import fit_metrics

SIZE = (64, 192)
SMALL = {"input_size": SIZE, "width": 0.25}


class FakeCalibration(Dataset):
    """In-memory batches in the DataModule's format: smooth random scenes, random φ within the range."""

    def __init__(self, n: int, representation: str, f: float = 100.0, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)

        def smooth(channels: int) -> torch.Tensor:
            # low-frequency content: i.i.d. pixel noise averages out to the same features for every sample
            return F.interpolate(torch.rand(n, channels, 4, 12, generator=g), size=SIZE, mode="bilinear")

        self.image, self.depth = smooth(3), smooth(1)
        rot = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.deg2rad(torch.tensor(40.0))
        trans = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 3.0
        self.phi = params_to_se3(torch.cat([rot, trans], dim=1))
        gt = torch.cat([torch.randn(n, 3, generator=g) * 0.1, torch.randn(n, 3, generator=g)], 1).double()
        self.T_gt = params_to_se3(gt)
        self.T_init = self.T_gt @ self.phi
        self.target = encode(self.phi, representation, 20.0, 1.5, f).float()

    def __len__(self) -> int:
        return len(self.target)

    def __getitem__(self, i: int) -> dict:
        return {
            "image": self.image[i],
            "depth": self.depth[i],
            "target": self.target[i],
            "phi": self.phi[i],
            "T_init": self.T_init[i],
            "T_gt": self.T_gt[i],
            "K": torch.eye(3, dtype=torch.float64),
            "frame_id": f"fake/{i:04d}",
        }


class FakeDataModule(L.LightningDataModule):
    def __init__(self, representation: str, n: int = 4, batch_size: int = 4) -> None:
        super().__init__()
        self.data = FakeCalibration(n, representation)
        self.batch_size = batch_size
        self.normalization = {
            "rgb_mean": self.data.image.mean(dim=(0, 2, 3)).tolist(),
            "depth_mean": self.data.depth.mean().item(),
        }

    def _loader(self) -> DataLoader:
        return DataLoader(self.data, batch_size=self.batch_size)

    train_dataloader = val_dataloader = test_dataloader = predict_dataloader = _loader


def _trainer(tmp_path, **kwargs) -> L.Trainer:
    defaults = dict(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )
    return L.Trainer(**{**defaults, **kwargs})


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"representation": "rodrigues"}, "representation"),
        ({"max_rotation_deg": -5.0}, "max_rotation_deg"),
        ({"max_rotation_deg": 0.0}, "max_rotation_deg"),
        ({"max_translation_m": 0.0}, "max_translation_m"),
        ({"max_translation_m": float("nan")}, "max_translation_m"),
        ({"f": 0.0}, "^f must"),
        ({"f": -100.0}, "^f must"),
        ({"input_size": (16, 192)}, r"input_size \(data.crop × data.scale .*\) .* = \(16, 192\) is smaller"),
        ({"input_size": (64,)}, "input_size must be"),
        ({"input_size": (64.5, 192)}, "input_size must be"),
        ({"width": 0.0}, "^width"),
        ({"depth_width": -1.0}, "^depth_width"),
        ({"lr": 0.0}, "^lr"),
        ({"eps": -1e-8}, "^eps"),
        ({"betas": (1.0, 0.999)}, "^betas"),
        ({"norm": "group"}, "^norm must be one of none, batch"),
        ({"norm": "batch", "norm_eval_fraction": 1.5}, r"^norm_eval_fraction must be a number in \[0, 1\]"),
        ({"norm": "batch", "norm_eval_fraction": -0.1}, r"^norm_eval_fraction must be a number in \[0, 1\]"),
        ({"norm_eval_fraction": 0.2}, "^norm_eval_fraction=0.2 needs norm='batch'"),
    ],
)
def test_bad_hparams_raise_naming_the_key(kwargs, error):
    with pytest.raises(ValueError, match=error):
        RegNet(**{**SMALL, **kwargs})


def test_missing_rgb_weights_file_names_the_key(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"rgb_weights: .*nin\.pth.*load_expert"):
        RegNet(**SMALL, rgb_weights=str(tmp_path / "nin.pth"))


@pytest.mark.parametrize("representation, dim", [("euler", 6), ("euler_range", 6), ("quaternion", 7),
                                                 ("dual_quaternion", 8)])
def test_output_shapes_and_decoded_phi(representation, dim):
    model = RegNet(representation=representation, **SMALL).eval()
    batch = FakeCalibration(3, representation)
    with torch.no_grad():
        out = model(batch.image, batch.depth)
        phi = model.predict_phi(batch.image, batch.depth)
    assert out.shape == (3, dim) and out.dtype == torch.float32
    assert phi.shape == (3, 4, 4) and phi.dtype == torch.float64
    check_rigid(phi)


def test_mean_adjustment_uses_the_buffers():
    model = RegNet(**SMALL).eval()
    data = FakeCalibration(2, "dual_quaternion")
    model.set_normalization(torch.tensor([0.1, 0.2, 0.3]), 0.05)
    assert model.rgb_mean.tolist() == pytest.approx([0.1, 0.2, 0.3]) and model.depth_mean.shape == (1,)
    with torch.no_grad():
        ours = model(data.image, data.depth)
        manual = model.network(data.image - torch.tensor([0.1, 0.2, 0.3]).view(1, 3, 1, 1), data.depth - 0.05)
        unadjusted = model.network(data.image, data.depth)
    torch.testing.assert_close(ours, manual)
    assert not torch.allclose(ours, unadjusted)
    with pytest.raises(ValueError, match="rgb_mean must be 3"):
        model.set_normalization([0.1, 0.2], 0.0)
    with pytest.raises(ValueError, match="depth_mean must be 1"):
        model.set_normalization([0.1, 0.2, 0.3], float("nan"))


def test_euclidean_loss_is_caffes():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(2, 5, 8, generator=g, dtype=torch.float64)
    expected = sum(((pred[b] - target[b]) ** 2).sum() for b in range(5)) / (2 * 5)
    torch.testing.assert_close(euclidean_loss(pred, target), expected)


def test_tiny_overfit_loss_falls(tmp_path):
    torch.manual_seed(0)
    dm = FakeDataModule("euler")
    model = RegNet(representation="euler", lr=1e-3, **SMALL)
    data = dm.data

    def loss() -> float:
        with torch.no_grad():
            return euclidean_loss(model(data.image, data.depth), data.target).item()

    model.set_normalization(**dm.normalization)
    before = loss()
    _trainer(tmp_path, max_steps=100, limit_val_batches=0).fit(model, datamodule=dm)
    after = loss()
    mean_predictor = euclidean_loss(data.target.mean(0, keepdim=True).expand_as(data.target), data.target)
    assert after < 0.05 * before
    assert after < 0.05 * mean_predictor.item()  # it tells the samples apart, not just their mean


def test_fit_checkpoint_round_trip_and_logged_names(tmp_path):
    torch.manual_seed(0)
    dm = FakeDataModule("quaternion", n=4, batch_size=2)
    model = RegNet(representation="quaternion", max_rotation_deg=10.0, max_translation_m=1.0, f=50.0, **SMALL)
    ckpt = ModelCheckpoint(dirpath=tmp_path, monitor="val/loss", save_last=True)
    trainer = _trainer(tmp_path, max_steps=2, enable_checkpointing=True, callbacks=[ckpt])
    trainer.fit(model, datamodule=dm)

    # on_fit_start adopted the DataModule's statistics
    assert model.rgb_mean.tolist() == pytest.approx(dm.normalization["rgb_mean"])
    assert model.depth_mean.item() == pytest.approx(dm.normalization["depth_mean"])
    assert model.depth_mean.item() != 0
    logged = set(trainer.callback_metrics)
    assert {"train/loss", "val/loss"} | {f"val/{name}" for name in METRIC_NAMES} <= logged

    restored = RegNet.load_expert(tmp_path / "last.ckpt")
    assert not restored.training
    assert dict(restored.hparams) == dict(model.hparams)
    assert restored.hparams.input_size == SIZE and restored.hparams.representation == "quaternion"
    torch.testing.assert_close(restored.rgb_mean, model.rgb_mean)
    torch.testing.assert_close(restored.depth_mean, model.depth_mean)
    model.eval()
    with torch.no_grad():
        image, depth = dm.data.image, dm.data.depth
        torch.testing.assert_close(restored(image, depth), model(image, depth))

    tested = _trainer(tmp_path).test(restored, datamodule=dm)[0]
    assert {f"test/{name}" for name in METRIC_NAMES} | {"test/loss"} <= set(tested)
    predictions = _trainer(tmp_path).predict(restored, datamodule=dm)
    assert predictions[0]["phi_hat"].shape == (2, 4, 4) and predictions[0]["output"].shape == (2, 7)
    assert predictions[0]["T_hat"].dtype == torch.float64
    assert predictions[0]["frame_id"] == ["fake/0000", "fake/0001"]


def test_corrected_estimate_is_exact_for_a_perfect_prediction():
    """Ĥ = T_init · φ̂⁻¹ recovers T_gt when the network outputs encode(φ): all errors ≈ 0."""
    model = RegNet(representation="dual_quaternion", **SMALL)
    data = FakeCalibration(3, "dual_quaternion")
    model.val_metrics.update(model._corrected(data.target.double(), data.T_init), data.T_gt)
    errors = model.val_metrics.compute()
    assert all(errors[name].item() < 1e-3 for name in METRIC_NAMES)


def test_load_expert_does_not_need_the_imagenet_file(tmp_path):
    source = RegNet(input_size=SIZE)  # width 1: the size NiN ImageNet weights fit
    blocks = [m for m in source.network.rgb if isinstance(m, NiNBlock)]
    state = {
        f"{name}.{p}": getattr(conv, p).detach() * 0 + i
        for i, (names, block) in enumerate(zip(CAFFE_RGB_LAYERS, blocks, strict=True))
        for name, conv in zip(names, block.convs, strict=True)
        for p in ("weight", "bias")
    }
    weights = tmp_path / "nin_imagenet.pth"
    torch.save(state, weights)
    model = RegNet(input_size=SIZE, rgb_weights=str(weights))
    assert (model.network.rgb[2].convs[0].weight == 1).all()  # conv2 got block index 1
    path = tmp_path / "expert.ckpt"
    torch.save({"hyper_parameters": dict(model.hparams), "state_dict": model.state_dict()}, path)
    weights.unlink()
    restored = RegNet.load_expert(path)
    assert restored.hparams.rgb_weights == str(weights)
    assert (restored.network.rgb[2].convs[0].weight == 1).all()


def test_load_expert_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="expert checkpoint not found: .*missing.ckpt"):
        RegNet.load_expert(tmp_path / "missing.ckpt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.ckpt")
    with pytest.raises(ValueError, match="other.ckpt: not a RegNet checkpoint"):
        RegNet.load_expert(tmp_path / "other.ckpt")

    # regressions: torch's state-dict RuntimeError and the constructor's bare message named no file
    model = RegNet(**SMALL)
    hp, state = dict(model.hparams), model.state_dict()
    cases = {
        "missing.ckpt": ({**hp}, {k: v for k, v in state.items() if k != "rgb_mean"},
                         r'missing.ckpt: its weights do not fit the network its hyperparameters describe '
                         r'\(Missing key\(s\) in state_dict: "rgb_mean"'),
        "width.ckpt": ({**hp, "width": 0.5}, state, r"width.ckpt: its weights do not fit .*size mismatch"),
        "range.ckpt": ({**hp, "max_rotation_deg": -1.0}, state,
                       r"range.ckpt: bad hyperparameters in the checkpoint \(max_rotation_deg must be"),
    }
    for name, (hparams, weights, message) in cases.items():
        torch.save({"hyper_parameters": hparams, "state_dict": weights}, tmp_path / name)
        with pytest.raises(ValueError, match=message):
            RegNet.load_expert(tmp_path / name)


class _WithSwappedImage(Dataset):
    """FakeCalibration items with ``image_swapped`` = the image of item ``(i + shift) mod n``."""

    def __init__(self, data: FakeCalibration, shift: int) -> None:
        self.data, self.shift = data, shift

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, i: int) -> dict:
        return {**self.data[i], "image_swapped": self.data.image[(i + self.shift) % len(self.data)]}


def test_validation_with_swapped_images_logs_the_camera_ratio(tmp_path):
    torch.manual_seed(0)
    data = FakeCalibration(4, "dual_quaternion")
    model = RegNet(representation="dual_quaternion", **SMALL)
    results = {}
    for shift in (0, 2):
        loader = DataLoader(_WithSwappedImage(data, shift), batch_size=2)
        results[shift] = _trainer(tmp_path).validate(model, dataloaders=loader, verbose=False)[0]
    same, other = results[0], results[2]
    assert {f"val_swapped/{name}" for name in METRIC_NAMES} <= set(same)
    # its own image as the "swapped" one: the same estimates, ratio exactly 1
    for name in METRIC_NAMES:
        assert same[f"val_swapped/{name}"] == pytest.approx(same[f"val/{name}"], rel=1e-6)
    assert same["val/camera_ratio_rotation"] == pytest.approx(1.0) == same["val/camera_ratio_translation"]
    # another item's image changes the output of a network that sees the image
    assert other["val/camera_ratio_rotation"] != pytest.approx(1.0, abs=1e-6)
    assert other["val/camera_ratio_translation"] == pytest.approx(
        other["val_swapped/translation_mae_m"] / other["val/translation_mae_m"], rel=1e-5)
    # without the key nothing is logged for it
    plain = _trainer(tmp_path).validate(model, dataloaders=DataLoader(data, batch_size=2), verbose=False)[0]
    assert not any(k.startswith("val_swapped/") or "camera_ratio" in k for k in plain)
    # fit_metrics (what checkpoint.monitor and a sweep's objective may name) is what validation logs
    assert set(same) == set(fit_metrics(swap_images=True)) - {"train/loss"}
    assert set(plain) == set(fit_metrics()) - {"train/loss"}


def test_validation_logs_live_stream_channels_and_warns_when_the_rgb_stream_is_dead(tmp_path, recwarn):
    torch.manual_seed(0)
    data = FakeCalibration(4, "dual_quaternion")
    model = RegNet(representation="dual_quaternion", **SMALL)
    fresh = _trainer(tmp_path).validate(model, dataloaders=DataLoader(data, batch_size=2), verbose=False)[0]
    assert fresh["val/rgb_live_channels"] > 0.5 and fresh["val/depth_live_channels"] > 0.5
    assert not [w for w in recwarn if "dead ReLUs" in str(w.message)]
    # the bench's e1 after 3k steps at lr 1e-3: every channel of the RGB stream's last block is zero
    last = [m for m in model.network.rgb.modules() if isinstance(m, torch.nn.Conv2d)][-1]
    with torch.no_grad():
        last.bias.fill_(-1e3)
    loader = DataLoader(_WithSwappedImage(data, 2), batch_size=2)
    with pytest.warns(UserWarning, match=r"the rgb stream's last block is zero in all 96 channels.*model\.lr"):
        dead = _trainer(tmp_path).validate(model, dataloaders=loader, verbose=False)[0]
    assert dead["val/rgb_live_channels"] == 0 and dead["val/depth_live_channels"] > 0.5
    # which is why another frame's image changes nothing
    assert dead["val/camera_ratio_rotation"] == 1.0 == dead["val/camera_ratio_translation"]


def _rgb_weights_file(model: RegNet, path) -> str:
    """The model's own RGB stream saved under the Caffe names, as `regnet pretrain-rgb` writes it."""
    blocks = [m for m in model.network.rgb if isinstance(m, NiNBlock)]
    state = {f"{name}.{p}": getattr(conv, p).detach().clone()
             for names, block in zip(CAFFE_RGB_LAYERS, blocks, strict=True)
             for name, conv in zip(names, block.convs, strict=True) for p in ("weight", "bias")}
    torch.save({"state_dict": state, "input_convention": "rgb_01"}, path)
    return str(path)


def test_freeze_rgb_trains_everything_but_the_rgb_stream(tmp_path):
    with pytest.raises(ValueError, match="freeze_rgb needs rgb_weights"):
        RegNet(freeze_rgb=True, **SMALL)
    torch.manual_seed(0)
    weights = _rgb_weights_file(RegNet(**SMALL), tmp_path / "rgb.pt")
    with pytest.raises(ValueError, match="freeze_rgb needs norm='none'.*BatchNorm statistics"):
        RegNet(rgb_weights=weights, freeze_rgb=True, norm="batch", **SMALL)
    model = RegNet(rgb_weights=weights, freeze_rgb=True, lr=1e-3, **SMALL)
    start = {k: v.clone() for k, v in model.network.state_dict().items()}
    ckpt = ModelCheckpoint(dirpath=tmp_path, save_last=True)
    _trainer(tmp_path, max_steps=3, limit_val_batches=0, enable_checkpointing=True, callbacks=[ckpt]).fit(
        model, datamodule=FakeDataModule("dual_quaternion", batch_size=2))
    after = model.network.state_dict()
    assert all(torch.equal(after[k], v) for k, v in start.items() if k.startswith("rgb."))
    assert not torch.equal(after["depth.0.convs.0.weight"], start["depth.0.convs.0.weight"])
    assert not torch.equal(after["fc1.weight"], start["fc1.weight"])
    # loading the trained expert needs neither the weights file nor the freezing
    Path(weights).unlink()
    restored = RegNet.load_expert(tmp_path / "last.ckpt")
    assert restored.hparams.freeze_rgb is True and restored.hparams.rgb_weights == weights
    torch.testing.assert_close(restored.network.state_dict()["rgb.4.convs.2.weight"], after["rgb.4.convs.2.weight"])


def test_rgb_lr_scale_steps_the_rgb_stream_by_its_own_learning_rate(tmp_path):
    """Adam's first step moves every weight by about its group's lr (the update is lr · m̂ / √v̂ = ±lr), so
    after one step the RGB stream's largest change is lr × rgb_lr_scale and the rest's is lr."""
    with pytest.raises(ValueError, match="rgb_lr_scale must be a finite number > 0"):
        RegNet(rgb_lr_scale=0.0, **SMALL)
    with pytest.raises(ValueError, match="rgb_lr_scale=0.1 with freeze_rgb: a frozen RGB stream has no learning"):
        RegNet(rgb_lr_scale=0.1, freeze_rgb=True, rgb_weights=tmp_path / "rgb.pt", **SMALL)
    torch.manual_seed(0)
    model = RegNet(lr=1e-3, rgb_lr_scale=0.01, **SMALL)
    start = {k: v.clone() for k, v in model.network.state_dict().items()}
    _trainer(tmp_path, max_steps=1, limit_val_batches=0).fit(model, datamodule=FakeDataModule("dual_quaternion"))
    moved = {k: (v - start[k]).abs().max().item() for k, v in model.network.state_dict().items()}
    rgb = max(v for k, v in moved.items() if k.startswith("rgb."))
    rest = max(v for k, v in moved.items() if not k.startswith("rgb."))
    # float32 weights of ~0.1 resolve a 1e-5 step to ~1e-8
    assert rgb == pytest.approx(1e-5, rel=1e-2) and rest == pytest.approx(1e-3, rel=1e-2)
    # the default keeps the single parameter group of the checkpoints written before the option
    assert len(RegNet(**SMALL).configure_optimizers().param_groups) == 1


def test_batch_norm_expert_round_trips_with_its_running_statistics_and_the_ema(tmp_path):
    """norm='batch' with the demo's EMA callback: the checkpoint holds the averaged running statistics, and
    the restored eval-mode expert gives the trained one's outputs."""
    from lightning.pytorch.callbacks import EMAWeightAveraging

    torch.manual_seed(0)
    dm = FakeDataModule("dual_quaternion", n=4, batch_size=2)
    model = RegNet(norm="batch", lr=1e-3, **SMALL)
    fresh = model.network.rgb[0].norms[0].running_var.clone()
    ckpt = ModelCheckpoint(dirpath=tmp_path, save_last=True)
    trainer = _trainer(tmp_path, max_steps=4, limit_val_batches=1, enable_checkpointing=True,
                       callbacks=[ckpt, EMAWeightAveraging(decay=0.5)])
    with pytest.warns(UserWarning, match="norm_eval_fraction=0: the expert only ever sees batch statistics"):
        trainer.fit(model, datamodule=dm)
    restored = RegNet.load_expert(tmp_path / "last.ckpt")
    assert restored.hparams.norm == "batch" and not restored.training
    stats = restored.network.rgb[0].norms[0]
    assert not torch.equal(stats.running_var, fresh) and stats.num_batches_tracked > 0
    saved = torch.load(tmp_path / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    torch.testing.assert_close(stats.running_mean, saved["network.rgb.0.norms.0.running_mean"])
    with torch.no_grad():
        out = restored(dm.data.image, dm.data.depth)
        alone = restored(dm.data.image[:1], dm.data.depth[:1])
    assert torch.isfinite(out).all()
    torch.testing.assert_close(alone, out[:1], rtol=1e-5, atol=1e-5)  # eval mode: no batch statistics


def test_norm_eval_fraction_freezes_the_batch_norm_statistics_for_the_last_steps(tmp_path, recwarn):
    """norm_eval_fraction=0.5 of 6 steps: BatchNorm statistics move in steps 0-2 and not in 3-5, while the
    weights (BatchNorm's affine ones included) still train; validation in between does not undo the freeze."""
    torch.manual_seed(0)
    dm = FakeDataModule("dual_quaternion", n=4, batch_size=2)
    model = RegNet(norm="batch", norm_eval_fraction=0.5, lr=1e-3, **SMALL)
    bn = model.network.rgb[0].norms[0]
    seen: list[tuple[int, torch.Tensor, torch.Tensor, bool]] = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            seen.append((trainer.global_step, bn.running_mean.clone(), bn.weight.detach().clone(), bn.training))

    trainer = _trainer(tmp_path, max_steps=6, val_check_interval=2, limit_val_batches=1, callbacks=[Record()])
    trainer.fit(model, datamodule=dm)
    assert [s[0] for s in seen] == [1, 2, 3, 4, 5, 6]
    assert [s[3] for s in seen] == [True, True, True, False, False, False]
    means = [s[1] for s in seen]
    assert not torch.equal(means[1], means[2])  # step 2 (the third) still updates the statistics
    assert all(torch.equal(means[2], m) for m in means[3:])
    assert not torch.equal(seen[3][2], seen[5][2])  # BatchNorm's weight keeps training
    assert not [w for w in recwarn if "norm_eval_fraction" in str(w.message)]


def test_norm_eval_fraction_needs_max_steps(tmp_path):
    dm = FakeDataModule("dual_quaternion", n=4, batch_size=2)
    model = RegNet(norm="batch", norm_eval_fraction=0.5, **SMALL)
    with pytest.raises(ValueError, match="norm_eval_fraction is a fraction of trainer.max_steps"):
        _trainer(tmp_path, max_epochs=1, limit_val_batches=0).fit(model, datamodule=dm)


def test_a_file_that_is_not_a_checkpoint_is_one_short_line_regression(tmp_path):
    """torch's weights-only refusal of a foreign file ran to paragraphs advising weights_only=False."""
    notes = tmp_path / "notes.ckpt"
    notes.write_text("# my notes\n")
    with pytest.raises(ValueError) as err:
        RegNet.load_expert(notes)
    assert str(err.value) == (f"{notes}: cannot read as a checkpoint (UnpicklingError: Weights only load failed: "
                              "Unsupported operand 35)")


@pytest.mark.parametrize("model_kwargs, data_kwargs, message", [
    ({}, {"max_rotation_deg": 2.0, "max_translation_m": 0.2},
     r"disagree on max_rotation_deg: model 20.0, data 2.0; max_translation_m: model 1.5, data 0.2"),
    ({"representation": "euler"}, {}, r"disagree on representation: model 'euler', data 'dual_quaternion'"),
    ({"f": 10.0}, {}, r"disagree on f: model 10.0, data 100.0"),
])
def test_a_model_and_datamodule_of_other_settings_are_refused_regression(tiny_synthetic_root, tmp_path, model_kwargs,
                                                                        data_kwargs, message):
    """Given to a Trainer in Python (the CLI links them), a 2°/0.2 m DataModule trained a 20°/1.5 m network: the
    targets were read 7.5× too large and every metric was wrong without a word; another representation was a size
    mismatch deep in the loss."""
    from regnet_pl.data.datamodule import CalibrationDataModule

    drives = ["2011_09_26/2011_09_26_drive_0001_sync"]
    dm = CalibrationDataModule(root=str(tiny_synthetic_root), train=drives, val=drives, test=drives, scale=0.2,
                               crop=(370, 1224), batch_size=2, **data_kwargs)
    model = RegNet(input_size=dm.input_size, width=0.125, **model_kwargs)
    with pytest.raises(ValueError, match=r"RegNet and CalibrationDataModule " + message):
        _trainer(tmp_path, fast_dev_run=True).fit(model, datamodule=dm)
    with pytest.raises(ValueError, match=message):
        _trainer(tmp_path).test(model, datamodule=dm)


def test_rgb_weights_given_as_a_path_leaves_a_checkpoint_the_cascade_loads(tmp_path):
    # a PosixPath in the hyperparameters made the checkpoint one that no weights-only load reads
    torch.manual_seed(0)
    weights = Path(_rgb_weights_file(RegNet(**SMALL), tmp_path / "rgb.pt"))
    model = RegNet(rgb_weights=weights, **SMALL)
    assert model.hparams.rgb_weights == str(weights)
    ckpt = ModelCheckpoint(dirpath=tmp_path, save_last=True)
    _trainer(tmp_path, max_steps=1, limit_val_batches=0, enable_checkpointing=True, callbacks=[ckpt]).fit(
        model, datamodule=FakeDataModule("dual_quaternion", batch_size=2))
    loaded = RegNet.load_expert(tmp_path / "last.ckpt")
    assert loaded.hparams.rgb_weights == str(weights)
