"""RegNet LightningModule against float64 oracles independent of the code: decoding at an expert's own range
and f, fc2's identity bias, the corrected estimate, the sample-weighted validation loss, the paper's defaults."""

from __future__ import annotations

import math
from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from regnet_pl.models import RegNet
from regnet_pl.models.nin import RegNetNetwork

SIZE = (64, 192)
SMALL = {"input_size": SIZE, "width": 0.25}


def _rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


# one expert off the defaults (20°, 1.5 m, f = 100), so a decode that used a default would show
RANGE = {"max_rotation_deg": 5.0, "max_translation_m": 0.4, "f": 50.0}
THETA = math.radians(3.0)  # about z
T = np.array([0.1, -0.2, 0.3])  # metres


def _raw_output(representation: str) -> np.ndarray:
    """The paper's encoding by hand: rotation part × f (or / range for euler_range), translation / range."""
    f, r, rot = RANGE["f"], RANGE["max_translation_m"], math.radians(RANGE["max_rotation_deg"])
    p = np.array([math.cos(THETA / 2), 0.0, 0.0, math.sin(THETA / 2)])
    if representation == "euler":  # code convention: 0.5·f·angles, angles (roll, pitch, yaw)
        return np.concatenate([0.5 * f * np.array([0.0, 0.0, THETA]), T / r])
    if representation == "euler_range":
        return np.concatenate([np.array([0.0, 0.0, THETA]) / rot, T / r])
    if representation == "quaternion":
        return np.concatenate([f * p, T / r])
    q = 0.5 * _hamilton(np.concatenate([[0.0], T]), p)  # q = ½ t ⊗ p
    return np.concatenate([f * p, q / (0.5 * r)])


@pytest.mark.parametrize("representation", ["euler", "euler_range", "quaternion", "dual_quaternion"])
def test_decode_reads_the_output_at_the_experts_own_range_and_f(representation):
    model = RegNet(representation=representation, **RANGE, **SMALL)
    phi = model.decode(torch.tensor(_raw_output(representation), dtype=torch.float32)[None])[0].numpy()
    # float32 output: its rounding, not the code's, limits the tolerance
    np.testing.assert_allclose(phi[:3, :3], _rz(THETA), atol=1e-6)
    np.testing.assert_allclose(phi[:3, 3], T, atol=1e-6)


@pytest.mark.parametrize("representation, expected", [
    ("dual_quaternion", [37.0, 0, 0, 0, 0, 0, 0, 0]), ("quaternion", [37.0, 0, 0, 0, 0, 0, 0]),
    ("euler", [0.0] * 6), ("euler_range", [0.0] * 6)])
def test_fc2_starts_at_the_encoded_identity_with_the_experts_f(representation, expected):
    model = RegNet(representation=representation, f=37.0, max_rotation_deg=2.0, max_translation_m=0.2, **SMALL)
    assert model.network.fc2.bias.tolist() == pytest.approx(expected)
    assert model.decode(model.network.fc2.bias.detach()[None])[0].numpy() == pytest.approx(np.eye(4), abs=1e-6)


def test_predicted_T_hat_is_T_init_times_the_inverse_of_phi_hat():
    """Paper Sec. III-C, Ĥ = H_init · φ̂⁻¹, against a hand-built inverse [Rᵀ, −Rᵀt]."""
    model = RegNet(representation="quaternion", **RANGE, **SMALL)
    T_init = np.eye(4)
    T_init[:3, :3], T_init[:3, 3] = _rx(0.2), [1.0, 2.0, -0.5]
    inv_phi = np.eye(4)
    inv_phi[:3, :3], inv_phi[:3, 3] = _rz(THETA).T, -_rz(THETA).T @ T
    output = torch.tensor(_raw_output("quaternion"), dtype=torch.float32)[None]
    got = model._corrected(output, torch.tensor(T_init)[None])[0].numpy()
    np.testing.assert_allclose(got, T_init @ inv_phi, atol=2e-6)
    # predict_step's T_hat is the same product: a network answering `output` for any input
    model.forward = lambda image, depth: output  # type: ignore[method-assign]
    batch = {"image": torch.zeros(1, 3, *SIZE), "depth": torch.zeros(1, 1, *SIZE), "T_init": torch.tensor(T_init)[None]}
    result = model.predict_step(batch, 0)
    np.testing.assert_allclose(result["T_hat"][0].numpy(), T_init @ inv_phi, atol=2e-6)
    np.testing.assert_allclose(result["phi_hat"][0].numpy(), np.linalg.inv(inv_phi), atol=2e-6)
    # the sample's own phi and T_gt come back float64 (as documented) whatever dtype the batch held
    batch |= {"phi": torch.eye(4)[None], "T_gt": torch.eye(4)[None]}
    result = model.predict_step(batch, 0)
    assert result["phi"].dtype == torch.float64 == result["T_gt"].dtype


class _Items(Dataset):
    def __init__(self, n: int) -> None:
        g = torch.Generator().manual_seed(1)
        self.image, self.depth = torch.rand(n, 3, *SIZE, generator=g), torch.rand(n, 1, *SIZE, generator=g)
        self.target = torch.randn(n, 8, generator=g)

    def __len__(self) -> int:
        return len(self.target)

    def __getitem__(self, i: int) -> dict:
        eye = torch.eye(4, dtype=torch.float64)
        return {"image": self.image[i], "depth": self.depth[i], "target": self.target[i], "T_init": eye,
                "T_gt": eye}


def test_val_loss_is_the_mean_over_items_when_the_last_batch_is_short(tmp_path):
    """val/loss = Σ_items ½‖ŷ − y‖² / N (float64), not the mean of the batch means (4 + 1 items here)."""
    torch.manual_seed(0)
    data = _Items(5)
    model = RegNet(representation="dual_quaternion", **SMALL).eval()
    with torch.no_grad():
        out = model(data.image, data.depth).double().numpy()
    expected = float((0.5 * ((out - data.target.double().numpy()) ** 2).sum(axis=1)).mean())
    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    logged = trainer.validate(model, dataloaders=DataLoader(data, batch_size=4), verbose=False)[0]
    assert logged["val/loss"] == pytest.approx(expected, rel=1e-5)


def test_defaults_are_the_papers_f_100_and_a_lighter_depth_stream():
    """f = 100 (Sec. IV-B) and the depth stream with half the RGB stream's channels (Sec. III-B)."""
    model = RegNet(input_size=SIZE)
    assert model.hparams.f == 100.0 and model.network.fc2.bias[0].item() == 100.0
    for net in (model.network, RegNetNetwork(8, input_size=SIZE)):
        rgb = [m.out_channels for m in net.rgb.modules() if isinstance(m, torch.nn.Conv2d)]
        depth = [m.out_channels for m in net.depth.modules() if isinstance(m, torch.nn.Conv2d)]
        assert rgb == [96] * 3 + [256] * 3 + [384] * 3
        assert depth == [48] * 3 + [128] * 3 + [192] * 3


@pytest.mark.parametrize("key", ["lr", "eps", "rgb_lr_scale", "width", "depth_width"])
def test_an_infinite_hparam_is_refused_naming_it(key):
    with pytest.raises(ValueError, match=f"^{key} must be a finite number > 0"):
        RegNet(**{**SMALL, key: math.inf})


def test_configure_optimizers_gives_the_rgb_stream_its_scaled_learning_rate():
    model = RegNet(lr=1e-4, rgb_lr_scale=0.1, betas=(0.8, 0.99), eps=1e-6, **SMALL)
    groups = model.configure_optimizers().param_groups
    rgb = {id(p) for p in model.network.rgb.parameters()}
    assert [g["lr"] for g in groups] == pytest.approx([1e-4, 1e-5])
    assert {id(p) for p in groups[1]["params"]} == rgb and not rgb & {id(p) for p in groups[0]["params"]}
    assert all(g["betas"] == (0.8, 0.99) and g["eps"] == 1e-6 for g in groups)


def _attach(model: RegNet, **trainer: object) -> None:
    """A stand-in trainer with only the attributes the hook reads."""
    model._trainer = SimpleNamespace(**trainer)  # type: ignore[assignment]


def test_norm_eval_fraction_freezes_batch_norm_for_the_last_fraction_of_the_steps():
    """0.25 of 8 steps: BatchNorm runs in eval mode from global step 6 on (0.5, the fit test's, is symmetric)."""
    model = RegNet(norm="batch", norm_eval_fraction=0.25, **SMALL)
    bns = [m for m in model.network.modules() if isinstance(m, nn.BatchNorm2d)]
    for step, eval_mode in ((1, False), (2, False), (5, False), (6, True), (7, True)):
        model.train()
        _attach(model, max_steps=8, global_step=step)
        model.on_train_batch_start({}, 0)
        assert all(bn.training != eval_mode for bn in bns), step


def test_a_datamodule_of_another_input_size_is_refused():
    model = RegNet(**SMALL)
    datamodule = SimpleNamespace(hparams={}, input_size=(96, 320))
    _attach(model, datamodule=datamodule)
    with pytest.raises(ValueError, match=r"disagree on input_size: model \(64, 192\), data \(96, 320\)"):
        model.setup("fit")
    datamodule.input_size = SIZE
    model.setup("fit")


@pytest.mark.parametrize("fraction", [0.0, 1.0])
def test_norm_eval_fraction_accepts_both_ends_of_0_to_1(fraction):
    assert RegNet(norm="batch", norm_eval_fraction=fraction, **SMALL).hparams.norm_eval_fraction == fraction
