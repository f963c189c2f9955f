"""The camera model applied after rendering: linear radiance -> digital numbers (DN).

The render is linear radiance (Mitsuba's units; the scene's white board border renders
at about 0.9). A monochrome CCD, like the paper's, turns it into an image in this order:

1. **Grey.** RGB is weighted with the Rec. 709 luminance weights (0.2126, 0.7152,
   0.0722), the same as sRGB's Y; the scene is grey apart from the aluminium mirror's
   faint tint, so the choice hardly matters, but it is fixed here.
2. **Defocus.** An optional Gaussian blur of ``blur_sigma`` px
   (:func:`scipy.ndimage.gaussian_filter`, edges extended), applied to radiance, before
   any noise, as optics do.
3. **Exposure.** ``signal_e = radiance * exposure * full_well`` electrons, clipped at 0.
4. **Shot noise.** Poisson(signal_e) when ``shot_noise``; the well saturates at
   ``full_well`` electrons.
5. **Read noise.** Gaussian, standard deviation ``read_noise`` electrons.
6. **Quantisation.** ``DN = clip(round(gain * e + black_level), 0, 2**bits - 1)``,
   as uint8 or uint16; round is half up, floor(x + 0.5), like an ADC.

The ``ideal`` model skips 2, 4, 5 and the gain: ``DN = round(65535 * clip(exposure *
radiance, 0, 1))`` as 16-bit, a convenience view of the linear value; the EXR stays the
reference.

Noise is drawn from :func:`view_rng` (scene seed, view index), so a view's image is
reproducible on its own, whatever order the views are rendered in.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

#: Rec. 709 / sRGB luminance weights for (R, G, B).
GREY_WEIGHTS = (0.2126, 0.7152, 0.0722)
IDEAL_BITS = 16


def to_grey(radiance: np.ndarray) -> np.ndarray:
    """(H, W) float64 grey radiance from (H, W, 3) RGB or (H, W) grey."""
    radiance = np.asarray(radiance, dtype=np.float64)
    if radiance.ndim == 2:
        return radiance
    if radiance.ndim == 3 and radiance.shape[2] == 3:
        return radiance @ np.asarray(GREY_WEIGHTS)
    if radiance.ndim == 3 and radiance.shape[2] == 1:
        return radiance[:, :, 0]
    raise ValueError(f"radiance: expected (H, W) or (H, W, 3), got shape {radiance.shape}")


def view_rng(seed: int, view: int) -> np.random.Generator:
    """The noise generator of view ``view`` of a scene with seed ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(view), 0x5E25]))


def output_bits(settings) -> int:
    """Bits per pixel of the PNG for these SensorSettings."""
    return IDEAL_BITS if settings.model == "ideal" else int(settings.bits)


def apply_sensor(radiance: np.ndarray, settings, rng: np.random.Generator | None = None) -> np.ndarray:
    """Turn a linear render into the camera's image.

    Parameters
    ----------
    radiance : (H, W, 3) RGB or (H, W) grey, linear
    settings : SensorSettings (``spherecat.scene.scenefile``): model, bits, exposure, full_well,
        shot_noise, read_noise (e-), gain (DN/e-), black_level (DN), blur_sigma (px)
    rng : numpy Generator for the noise; required for the ``ccd`` model with noise.

    Returns
    -------
    (H, W) uint8 or uint16 DN image (see :func:`output_bits`).
    """
    grey = to_grey(radiance)
    if settings.model == "ideal":
        scale = 2.0**IDEAL_BITS - 1.0
        return np.floor(scale * np.clip(settings.exposure * grey, 0.0, 1.0) + 0.5).astype(np.uint16)
    if settings.model != "ccd":
        raise ValueError(f"settings.model: expected 'ccd' or 'ideal', got {settings.model!r}")
    if settings.blur_sigma > 0:
        grey = ndimage.gaussian_filter(grey, settings.blur_sigma, mode="nearest")
    electrons = np.maximum(grey * (settings.exposure * settings.full_well), 0.0)
    noisy = settings.shot_noise or settings.read_noise > 0
    if noisy and rng is None:
        raise ValueError("rng: a random generator is needed for a noisy sensor")
    if settings.shot_noise:
        electrons = rng.poisson(electrons).astype(np.float64)
    electrons = np.minimum(electrons, settings.full_well)
    if settings.read_noise > 0:
        electrons = electrons + rng.normal(0.0, settings.read_noise, electrons.shape)
    top = 2.0**settings.bits - 1.0
    dn = np.clip(np.floor(settings.gain * electrons + settings.black_level + 0.5), 0.0, top)
    return dn.astype(np.uint8 if settings.bits <= 8 else np.uint16)
