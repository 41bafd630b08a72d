"""Photometric jitter of training camera images: the camera's look changes, the geometry does not.

A network trained on one camera (or on the synthetic renderer) sees one exposure, contrast, white balance
and sharpness. The KITTI sample's images have 2.2× the contrast of the synthetic drives' (per-channel
standard deviation 87 against 39 of 255), and a contrast change alone moves the bench cascade's estimate on
them by 48 cm (docs/accuracy.md). The jitter draws, per training sample, changes of that size, so what the
RGB stream learns has to survive them. Only the image changes: the points, φ and the target do not, so the
sample stays exactly right.
"""

from __future__ import annotations

import math

import cv2
import torch
from torch import Tensor

__all__ = ["MAX_STRENGTH", "PhotometricJitter"]

MAX_STRENGTH = 2.0

# The ranges at strength 1; a strength s scales every log-factor and offset by s.
# contrast ×[1/2.5, 2.5] about the image's grey mean: takes a synthetic image's σ to within 10 % of KITTI's on
# the top 5 % of draws (clipping keeps the rest lower; strength 2 exceeds it on a tenth)
CONTRAST = math.log(2.5)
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
        if (image.ndim != 3 or image.shape[0] != 3 or image.device.type != "cpu"
                or image.dtype not in (torch.float32, torch.float64)):
            raise ValueError(f"PhotometricJitter: expected a (3, H, W) float32 or float64 image on the CPU, got "
                             f"shape {tuple(image.shape)}, {image.dtype} on {image.device}")
        s = self.strength
        u = (torch.rand(10, generator=generator, dtype=torch.float64) * 2 - 1).tolist()  # uniform in [-1, 1]
        gains = torch.exp(torch.tensor(u[:3], dtype=torch.float64) * (s * WHITE_BALANCE))
        saturation = math.exp(u[3] * s * SATURATION)
        contrast = math.exp(u[4] * s * CONTRAST)
        luma = torch.tensor(_LUMA, dtype=torch.float64)
        # White balance, saturation about each pixel's grey, contrast about the image's mean grey and brightness
        # are one affine colour map, applied in one product instead of a pass over the image for each.
        # Saturation keeps a pixel's grey (the luma weights sum to 1), so the mean grey is that after the gains.
        colour = contrast * (saturation * torch.eye(3, dtype=torch.float64)
                             + (1 - saturation) * luma.expand(3, 3)) * gains
        mean_grey = float(luma @ (gains * image.mean(dim=(1, 2), dtype=torch.float64)))
        offset = (1 - contrast) * mean_grey + u[5] * s * BRIGHTNESS
        h, w = image.shape[1:]
        out = (colour.to(image.dtype) @ image.reshape(3, h * w)).add_(offset).clamp_(0.0, 1.0)
        # cv2's pow takes a quarter of torch's time on one core
        planes = cv2.pow(out.numpy().reshape(3 * h, w), math.exp(u[6] * s * GAMMA)).reshape(3, h, w)
        if (u[7] + 1) / 2 < BLUR_P * min(s, 1.0):
            sigma = BLUR_SIGMA[0] + (u[8] + 1) / 2 * (BLUR_SIGMA[1] - BLUR_SIGMA[0])
            for plane in planes:
                plane[...] = cv2.GaussianBlur(plane, (0, 0), sigma)
        out = torch.from_numpy(planes)
        sigma_noise = (u[9] + 1) / 2 * s * NOISE
        if sigma_noise > 0:
            out.add_(torch.randn(out.shape, generator=generator, dtype=out.dtype), alpha=sigma_noise)
        return out.clamp_(0.0, 1.0)
