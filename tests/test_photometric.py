"""Photometric jitter: unchanged at strength 0, bounded, reproducible, never in place, and wide enough to cover
the KITTI sample's contrast."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from regnet_pl.data import photometric
from regnet_pl.data.photometric import PhotometricJitter


def _image(seed: int = 0, size: tuple[int, int] = (24, 40)) -> torch.Tensor:
    return torch.rand((3, *size), generator=torch.Generator().manual_seed(seed))


def test_strength_zero_is_off():
    assert not PhotometricJitter(0.0)
    assert PhotometricJitter(0.5)


@pytest.mark.parametrize("strength", [-1e-3, 2.01, math.nan])
def test_strength_out_of_range_names_the_key(strength):
    with pytest.raises(ValueError, match=r"data\.photometric must be in \[0, 2\]"):
        PhotometricJitter(strength)


@pytest.mark.parametrize("image", [torch.rand(1, 3, 4, 4), torch.rand(4, 4, 3), torch.zeros(3, 4, 4, dtype=torch.uint8),
                                   torch.rand(3, 4, 4).half()])
def test_shape_and_dtype_are_checked(image):
    with pytest.raises(ValueError, match=r"expected a \(3, H, W\) float32 or float64 image on the CPU"):
        PhotometricJitter(1.0)(image, torch.Generator())


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), strength=st.floats(0.05, 2.0))
def test_output_is_a_bounded_new_image_of_the_same_shape(seed, strength):
    image = _image(seed)
    before = image.clone()
    out = PhotometricJitter(strength)(image, torch.Generator().manual_seed(seed))
    assert out.shape == image.shape and out.dtype == image.dtype and out.is_contiguous()
    assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1
    torch.testing.assert_close(image, before, atol=0, rtol=0)  # never in place: cached images are shared


def test_same_generator_state_same_jitter():
    image, jitter = _image(), PhotometricJitter(1.0)
    a = jitter(image, torch.Generator().manual_seed(3))
    b = jitter(image, torch.Generator().manual_seed(3))
    c = jitter(image, torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert not torch.equal(a, c)


def test_contrast_alone_against_a_float64_oracle(monkeypatch):
    """With every other change switched off, the jitter is c·(x − mean grey) + mean grey, clipped."""
    for name in ("BRIGHTNESS", "GAMMA", "SATURATION", "WHITE_BALANCE", "NOISE", "BLUR_P"):
        monkeypatch.setattr(photometric, name, 0.0)
    image = _image(1).double() * 0.5 + 0.25
    gen = torch.Generator().manual_seed(5)
    u = torch.rand(10, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 2 - 1
    c = math.exp(u[4].item() * photometric.CONTRAST)
    grey = (image * torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64).view(3, 1, 1)).sum(0).mean()
    expected = (grey + (image - grey) * c).clamp(0, 1)
    torch.testing.assert_close(PhotometricJitter(1.0)(image, gen), expected, atol=1e-12, rtol=0)


def test_fused_colour_map_against_a_step_by_step_float64_oracle(monkeypatch):
    """The one affine colour map equals white balance, then saturation about each pixel's grey, then contrast
    about the image's mean grey, brightness, clipping and gamma, one after the other (blur and noise off)."""
    monkeypatch.setattr(photometric, "NOISE", 0.0)
    monkeypatch.setattr(photometric, "BLUR_P", 0.0)
    luma = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64).view(3, 1, 1)
    for seed in range(20):
        image = _image(seed).double()
        u = torch.rand(10, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 - 1
        s = 1.5
        x = image * torch.exp(u[:3] * s * photometric.WHITE_BALANCE).view(3, 1, 1)
        grey = (x * luma).sum(0, keepdim=True)
        x = grey + (x - grey) * math.exp(u[3].item() * s * photometric.SATURATION)
        mean = grey.mean()
        contrast = math.exp(u[4].item() * s * photometric.CONTRAST)
        x = mean + (x - mean) * contrast + u[5].item() * s * photometric.BRIGHTNESS
        expected = x.clamp(0, 1) ** math.exp(u[6].item() * s * photometric.GAMMA)
        out = PhotometricJitter(s)(image, torch.Generator().manual_seed(seed))
        torch.testing.assert_close(out, expected, atol=1e-9, rtol=0)


def test_noise_alone_is_gaussian_of_the_drawn_sigma(monkeypatch):
    """With every other change off, the jitter adds i.i.d. Gaussian noise of σ = (u₉ + 1) / 2 · s · NOISE per
    pixel and channel: on a mid-grey image (nothing clipped) the residual has that σ, no mean and no
    correlation between neighbours, and it is the generator's next normal draws after the ten uniforms."""
    for name in ("CONTRAST", "BRIGHTNESS", "GAMMA", "SATURATION", "WHITE_BALANCE", "BLUR_P"):
        monkeypatch.setattr(photometric, name, 0.0)
    image = torch.full((3, 120, 160), 0.5, dtype=torch.float64)
    s = 1.5
    for seed in range(3):
        gen = torch.Generator().manual_seed(seed)
        u = torch.rand(10, generator=gen, dtype=torch.float64) * 2 - 1
        sigma = (u[9].item() + 1) / 2 * s * photometric.NOISE
        expected = (image + sigma * torch.randn(image.shape, generator=gen, dtype=torch.float64)).clamp(0, 1)
        residual = PhotometricJitter(s)(image, torch.Generator().manual_seed(seed)) - image
        torch.testing.assert_close(residual + image, expected, atol=1e-12, rtol=0)
        assert sigma > 0.01 and float(residual.std()) == pytest.approx(sigma, rel=0.02)  # 57.6k draws: ±0.3 %
        assert abs(float(residual.mean())) < 4 * sigma / math.sqrt(residual.numel())
        lag = float((residual[..., 1:] * residual[..., :-1]).mean()) / sigma**2
        assert abs(lag) < 0.02  # neighbours independent: not a blurred or shared noise field


def test_blur_against_opencv_on_each_channel(monkeypatch):
    """With the blur always drawn and every other change off, the jitter is a Gaussian blur of each channel."""
    for name in ("CONTRAST", "BRIGHTNESS", "GAMMA", "SATURATION", "WHITE_BALANCE", "NOISE"):
        monkeypatch.setattr(photometric, name, 0.0)
    monkeypatch.setattr(photometric, "BLUR_P", 1.0)
    image = _image(3, (30, 50))
    u = torch.rand(10, generator=torch.Generator().manual_seed(8), dtype=torch.float64) * 2 - 1
    sigma = photometric.BLUR_SIGMA[0] + (u[8].item() + 1) / 2 * (photometric.BLUR_SIGMA[1] - photometric.BLUR_SIGMA[0])
    hwc = cv2.GaussianBlur(np.ascontiguousarray(image.permute(1, 2, 0).numpy()), (0, 0), sigma)
    out = PhotometricJitter(1.0)(image, torch.Generator().manual_seed(8))
    torch.testing.assert_close(out, torch.from_numpy(hwc).permute(2, 0, 1), atol=1e-6, rtol=0)
    assert not torch.allclose(out, image, atol=1e-3)


def test_regression_the_contrast_range_covers_the_kitti_sample(kitti_sample_root):
    """Regression test for the synthetic-to-real gap in contrast: a KITTI image brought to the synthetic drives'
    contrast (per-channel σ 39 of 255, ×0.45) comes within 10 % of its own, σ 87, on the top 5 % of jitters at
    strength 1 (clipping keeps the rest lower; measured 95th percentile 80) and exceeds it on a tenth of them at
    strength 2, while many jitters lower the contrast instead."""
    path = next((kitti_sample_root / "2011_09_26").glob("*/image_02/data/*.png"))
    rgb = torch.from_numpy(cv2.imread(str(path))[..., ::-1].copy()).permute(2, 0, 1).float().div(255)
    kitti_std = rgb.reshape(3, -1).std(dim=1).mean().item()
    grey = rgb.mean()
    synthetic_like = grey + (rgb - grey) * (39.0 / 255 / kitti_std)
    synthetic_like = torch.nn.functional.interpolate(synthetic_like[None], scale_factor=0.25, mode="area")[0]
    def stds(strength: float) -> np.ndarray:
        jitter, gen = PhotometricJitter(strength), torch.Generator().manual_seed(0)
        return np.array([jitter(synthetic_like, gen).reshape(3, -1).std(dim=1).mean().item() for _ in range(300)])
    at_1, at_2 = stds(1.0), stds(2.0)
    assert np.percentile(at_1, 95) > 0.9 * kitti_std and (at_1 < 39.0 / 255).mean() > 0.2
    assert (at_2 >= kitti_std).mean() > 0.1


def test_jittered_contrast_spreads_both_ways():
    image = _image(2, (48, 64)) * 0.4 + 0.3
    jitter, gen = PhotometricJitter(1.0), torch.Generator().manual_seed(0)
    ratios = np.array([jitter(image, gen).std().item() / image.std().item() for _ in range(200)])
    assert (ratios < 0.7).mean() > 0.15 and (ratios > 1.4).mean() > 0.15


@pytest.mark.parametrize("strength", [0.5, 1.0, 2.0])
def test_blur_is_drawn_with_probability_half_at_most(monkeypatch, strength):
    """The blur is drawn when (u₇ + 1) / 2 < BLUR_P · min(s, 1): strength above 1 widens the other ranges but
    blurs no more often than half the samples (every image blurred would be a new camera, not a jitter)."""
    for name in ("CONTRAST", "BRIGHTNESS", "GAMMA", "SATURATION", "WHITE_BALANCE", "NOISE"):
        monkeypatch.setattr(photometric, name, 0.0)
    image, jitter, drawn = _image(4), PhotometricJitter(strength), []
    for seed in range(200):
        u7 = (torch.rand(10, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 - 1)[7].item()
        blurred = not torch.allclose(jitter(image, torch.Generator().manual_seed(seed)), image, atol=1e-6, rtol=0)
        assert blurred == ((u7 + 1) / 2 < photometric.BLUR_P * min(strength, 1.0)), seed
        drawn.append(blurred)
    assert np.mean(drawn) == pytest.approx(photometric.BLUR_P * min(strength, 1.0), abs=0.1)  # 200 draws: σ ≤ 0.035
