"""Sensor models: a Kinect-like depth camera and a simple colour camera.

Depth (:func:`simulate_depth`) starts from the exact rendered ``z`` and
- adds axial noise growing with distance and incidence angle, the Kinect v1 model of Nguyen et
  al. (3DIMPVT 2012): ``σ(z, θ) = a + b (z − z0)² + c / √z · θ² / (π/2 − θ)²`` metres;
- drops pixels beyond ``[min_depth, max_depth]``, at grazing incidence, at depth
  discontinuities (a band ``edge_width`` pixels wide, as structured light loses the pattern
  there) and a few at random;
- stores uint16 millimetres, ``0`` = invalid.

Colour (:func:`simulate_color`) takes linear radiance and applies a lens blur, exposure, shot
and read noise in electrons (the heteroscedastic Gaussian model: variance = signal electrons +
read noise², the normal approximation of Poisson shot noise), analogue gain, ADC quantisation
and the sRGB curve.
"""

from __future__ import annotations

import functools
import math

import kornia
import numpy as np
from scipy import ndimage

from reloc.data.synth.config import SensorConfig

__all__ = [
    "srgb_encode",
    "srgb_decode",
    "ray_directions",
    "depth_sigma",
    "discontinuities",
    "simulate_depth",
    "simulate_color",
    "combine_subframes",
    "gaussian_blur",
]


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear ``[0, 1]`` → sRGB ``[0, 1]`` (IEC 61966-2-1)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(x: np.ndarray) -> np.ndarray:
    """sRGB ``[0, 1]`` → linear ``[0, 1]``."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def ray_directions(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """Unit viewing rays ``(H, W, 3)`` of the pixel centres, camera frame (OpenCV axes)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1)
    rays = pix @ np.linalg.inv(np.asarray(K, np.float64)).T
    return (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)


def depth_sigma(z: np.ndarray, theta: np.ndarray | float, s: SensorConfig) -> np.ndarray:
    """Axial noise standard deviation (m) at depth ``z`` (m) and incidence angle ``theta`` (rad)."""
    z = np.asarray(z)
    z = z if z.dtype in (np.float32, np.float64) else z.astype(np.float64)
    f = z.dtype.type
    theta = np.clip(np.asarray(theta, z.dtype), 0.0, f(math.radians(89.0)))
    angular = f(s.sigma_angle) / np.sqrt(np.maximum(z, f(1e-3))) * theta**2 / (f(math.pi / 2) - theta) ** 2
    return f(s.sigma_base) + f(s.sigma_quad) * (z - f(s.sigma_z0)) ** 2 + angular


def _dilate(mask: np.ndarray, width: int) -> np.ndarray:
    """Square dilation of a boolean mask by ``width`` pixels (nothing outside the image)."""
    if width <= 0:
        return mask.copy()
    return ndimage.maximum_filter(mask, size=2 * width + 1, mode="constant", cval=False)


def discontinuities(z: np.ndarray, relative: float, width: int) -> np.ndarray:
    """Pixels next to a depth jump larger than ``relative · z`` (or to no surface), dilated by ``width``."""
    z = np.asarray(z, np.float32)
    edge = np.zeros(z.shape, bool)
    for a, b in ((np.s_[1:, :], np.s_[:-1, :]), (np.s_[:, 1:], np.s_[:, :-1])):
        za, zb = z[a], z[b]
        jump = (np.abs(za - zb) > relative * np.minimum(za, zb)) | ((za > 0) != (zb > 0))
        edge[a] |= jump
        edge[b] |= jump
    return _dilate(edge, width)


def simulate_depth(
    z: np.ndarray,
    cos_incidence: np.ndarray,
    s: SensorConfig,
    rng: np.random.Generator,
    noise_scale: float = 1.0,
    invalid: np.ndarray | None = None,
) -> np.ndarray:
    """Kinect-like uint16 millimetre depth from exact camera-frame ``z`` (metres, 0 = nothing).

    ``cos_incidence`` is the cosine of the angle between each pixel's ray and the surface normal;
    ``invalid`` marks extra pixels to drop (e.g. lost to motion); ``noise_scale`` multiplies σ.
    """
    z = np.asarray(z, np.float32)
    cos_t = np.clip(np.asarray(cos_incidence, np.float32), 0.0, 1.0)
    valid = (z >= s.min_depth) & (z <= s.max_depth)
    valid &= cos_t > math.cos(math.radians(s.grazing_deg))
    valid &= ~discontinuities(z, s.edge_relative, s.edge_width)
    if invalid is not None:
        valid &= ~invalid
    if s.dropout > 0:
        valid &= rng.random(z.shape, dtype=np.float32) >= s.dropout
    out = z
    if s.depth_noise and noise_scale > 0:
        sigma = depth_sigma(z, np.arccos(cos_t), s)
        out = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma * np.float32(noise_scale)
    mm = np.clip(np.rint(out * np.float32(1000.0)), 1, 65535)
    return np.where(valid, mm, 0).astype(np.uint16)


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of an ``(H, W, C)`` image, reflected borders (kernel from Kornia)."""
    if sigma <= 0:
        return img
    r = max(1, int(3 * sigma))  # taps beyond 3 sigma carry < 0.3% of the weight
    k = kornia.filters.get_gaussian_kernel1d(2 * r + 1, sigma)[0].numpy().astype(np.float32)
    H, W = img.shape[:2]
    p = np.pad(img, ((r, r), (r, r), (0, 0)), mode="reflect")
    rows = sum(k[i] * p[:, i : i + W] for i in range(2 * r + 1))
    return sum(k[i] * rows[i : i + H] for i in range(2 * r + 1)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _srgb_lut(bits: int) -> np.ndarray:
    levels = 2**bits - 1
    return np.rint(srgb_encode(np.arange(levels + 1) / levels) * 255.0).astype(np.uint8)


def simulate_color(
    radiance: np.ndarray,
    s: SensorConfig,
    rng: np.random.Generator,
    light: float = 1.0,
    gain: float = 1.0,
) -> np.ndarray:
    """8-bit sRGB image from linear radiance ``(H, W, 3)`` (1.0 = the sensor's full well at gain 1).

    ``light`` scales the scene's radiance (night: little light reaches the sensor), ``gain`` is the
    analogue gain applied before the ADC (the camera brightening a dark scene, noise included).
    """
    img = gaussian_blur(np.asarray(radiance, np.float32), s.blur_sigma)
    electrons = np.clip(img * np.float32(s.exposure * light * s.full_well), 0.0, 2.0 * s.full_well)
    if s.color_noise:
        std = np.sqrt(electrons + np.float32(s.read_noise**2))
        electrons = electrons + std * rng.standard_normal(electrons.shape, dtype=np.float32)
    levels = 2**s.adc_bits - 1
    code = np.rint(np.clip(electrons * np.float32(gain / s.full_well), 0.0, 1.0) * np.float32(levels)).astype(np.int32)
    return _srgb_lut(s.adc_bits)[code]


def combine_subframes(depths: list[np.ndarray], disagreement: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth seen during an exposure: the mean of sub-frame depths, ``invalid`` where they disagree.

    Returns ``(z, invalid)``: ``invalid`` where any sub-frame saw nothing or the sub-frame depths
    spread by more than ``disagreement`` metres (the pattern smears across a moving edge).
    """
    stack = np.stack(depths).astype(np.float32)
    invalid = (stack <= 0).any(0) | (stack.max(0) - stack.min(0) > disagreement)
    return stack.mean(0), invalid
