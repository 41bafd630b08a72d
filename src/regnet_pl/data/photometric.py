"""Photometric jitter of training camera images: the camera's look changes, the geometry does not.

A network trained on one camera (or on the synthetic renderer) sees one exposure, contrast, white balance
and sharpness. The KITTI sample's images have 2.2× the contrast of the synthetic drives' (per-channel
standard deviation 87 against 39 of 255), and a contrast change alone moves the bench cascade's estimate on
them by 0.5 m (docs/accuracy.md). The jitter draws, per training sample, changes of that size, so what the
RGB stream learns has to survive them. Only the image changes: the points, φ and the target do not, so the
sample stays exactly right.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from torch import Tensor

__all__ = ["MAX_STRENGTH", "PhotometricJitter"]

MAX_STRENGTH = 2.0

# The ranges at strength 1; a strength s scales every log-factor and offset by s.
CONTRAST = math.log(2.5)       # contrast ×[1/2.5, 2.5] about the image's grey mean: covers KITTI's 2.2×
BRIGHTNESS = 0.15              # added to every channel, image in [0, 1]
GAMMA = math.log(1.5)          # exponent ×[1/1.5, 1.5]
SATURATION = math.log(2.0)     # distance from grey ×[1/2, 2]
WHITE_BALANCE = math.log(1.1)  # per-channel gain ×[1/1.1, 1.1]
NOISE = 0.03                   # σ of per-pixel Gaussian noise, up to
BLUR_P = 0.5                   # probability of a Gaussian blur …
BLUR_SIGMA = (0.3, 1.2)        # … of this σ in pixels (network size)

# ITU-R BT.601 luma of RGB
_LUMA = (0.299, 0.587, 0.114)


class PhotometricJitter:
    """Random photometric change of a (3, H, W) RGB image in [0, 1]; ``strength`` 0 leaves it unchanged.

    Draws come from the caller's generator, so a seeded training run jitters the same way every time.
    The input is never modified (cached images are shared between samples).
    """

    def __init__(self, strength: float) -> None:
        if not 0 <= strength <= MAX_STRENGTH:
            raise ValueError(f"data.photometric must be in [0, {MAX_STRENGTH:g}], got {strength!r}")
        self.strength = float(strength)

    def __bool__(self) -> bool:
        return self.strength > 0

    def __call__(self, image: Tensor, generator: torch.Generator) -> Tensor:
        if image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(f"PhotometricJitter: expected a (3, H, W) image, got shape {tuple(image.shape)}")
        s = self.strength
        u = torch.rand(10, generator=generator, dtype=torch.float64) * 2 - 1  # uniform in [-1, 1]
        gains = torch.exp(u[:3] * (s * WHITE_BALANCE)).to(image.dtype).view(3, 1, 1)
        out = image * gains
        grey = (out * torch.tensor(_LUMA, dtype=image.dtype).view(3, 1, 1)).sum(dim=0, keepdim=True)
        out = grey + (out - grey) * math.exp(u[3].item() * s * SATURATION)
        mean = grey.mean()
        out = mean + (out - mean) * math.exp(u[4].item() * s * CONTRAST) + u[5].item() * s * BRIGHTNESS
        out = out.clamp_(0.0, 1.0).pow_(math.exp(u[6].item() * s * GAMMA))
        if (u[7].item() + 1) / 2 < BLUR_P * min(s, 1.0):
            sigma = BLUR_SIGMA[0] + (u[8].item() + 1) / 2 * (BLUR_SIGMA[1] - BLUR_SIGMA[0])
            hwc = np.ascontiguousarray(out.permute(1, 2, 0).numpy())
            out = torch.from_numpy(cv2.GaussianBlur(hwc, (0, 0), sigma)).permute(2, 0, 1)
        sigma_noise = (u[9].item() + 1) / 2 * s * NOISE
        if sigma_noise > 0:
            out = out + torch.randn(out.shape, generator=generator, dtype=out.dtype) * sigma_noise
        return out.clamp_(0.0, 1.0).contiguous()
