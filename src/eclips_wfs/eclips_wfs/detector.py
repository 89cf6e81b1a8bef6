"""The ZWFS camera: binning to N pixels across, photon and read noise.

The normalized pupil-grid intensity of a ZWFS model (``P^2`` without the dot)
is averaged over blocks of ``n / N`` pupil-grid pixels, so a fully illuminated
camera pixel reads 1, then scaled by ``PhotonBudget.photons_per_pixel``
(the mean photons of such a pixel for the magnitude and exposure). Noise is
Poisson photon noise plus Gaussian read noise (1 e- rms by default), drawn
from a caller's ``numpy.random.Generator``; images are in electrons
(quantum efficiency folded into the budget's throughput).

Pixels whose mean is at least ``GAUSSIAN_PHOTON_THRESHOLD_E`` draw their photon
noise from the normal distribution of the same mean and variance: there
the Poisson law's skewness, 1/sqrt(mean), is below 1 %, and the normal draw is
ten times faster (numpy's Poisson sampler costs about 0.1 us a pixel, 0.4 ms
for a 64x64 frame: 40 % of a 1 kHz frame budget). Bright pixels are therefore
not whole numbers of electrons; the mean and variance are exact.
"""
from __future__ import annotations

import numpy as np

from eclips_disturbance.pupil import bin_image
from eclips_wfs.photometry import PhotonBudget
from eclips_wfs.zwfs import FastZwfs

SUPPORTED_PIXELS_ACROSS = (8, 16, 32, 64, 128)
GAUSSIAN_PHOTON_THRESHOLD_E = 1e4


class ZwfsDetector:
    """A ZWFS model seen through a binned, noisy camera.

    Parameters
    ----------
    model : FourierZwfs or FastZwfs
        Anything with ``intensity(opd_m) -> (n, n)`` and ``wavelength_m``. A
        `FastZwfs` is binned from its intensity change on the lit pixels only.
    pixels_across : int
        Camera pixels across the pupil grid (8, 16, 32, 64 or 128 for 128 px).
    budget : PhotonBudget, optional
        Photon budget (Table 1 defaults).
    read_noise_e : float
        Read noise, e- rms per pixel per frame.
    """

    def __init__(self, model, pixels_across: int = 64, budget: PhotonBudget | None = None,
                 read_noise_e: float = 1.0):
        n = model.grid_size_px
        if pixels_across < 1 or n % pixels_across:
            raise ValueError(f"pixels_across must divide the model grid ({n} px), "
                             f"got {pixels_across}")
        if read_noise_e < 0:
            raise ValueError(f"read_noise_e must be >= 0, got {read_noise_e}")
        self.model = model
        self.pixels_across = int(pixels_across)
        self.budget = budget if budget is not None else PhotonBudget()
        self.read_noise_e = float(read_noise_e)
        self._reference = bin_image(model.intensity(np.zeros((n, n))), pixels_across)
        self._photons_key = None
        self._photons = 0.0
        self._lit_camera_pixels = None
        if isinstance(model, FastZwfs):
            f = n // self.pixels_across
            row, col = np.divmod(model.lit_pixels, n)
            self._lit_camera_pixels = (row // f) * self.pixels_across + col // f

    @property
    def wavelength_m(self) -> float:
        return self.model.wavelength_m

    def normalized_image(self, opd_m) -> np.ndarray:
        """Noiseless binned intensity (N, N), 1 for a fully lit pixel without the dot."""
        if self._lit_camera_pixels is None:
            return bin_image(self.model.intensity(opd_m), self.pixels_across)
        # The flat-wavefront image plus the binned change: the unlit pupil-grid
        # pixels never change, and the change keeps its precision (see FastZwfs).
        change = np.bincount(self._lit_camera_pixels, weights=self.model.lit_intensity_change(opd_m),
                             minlength=self.pixels_across ** 2)
        change *= 1.0 / (self.model.grid_size_px // self.pixels_across) ** 2
        return self._reference + change.reshape(self.pixels_across, self.pixels_across)

    def reference_normalized(self) -> np.ndarray:
        """Noiseless binned intensity for a flat wavefront (N, N)."""
        return self._reference.copy()

    def photons_per_pixel(self, magnitude_v: float, exposure_s: float) -> float:
        """Mean photons of a fully lit camera pixel in one exposure."""
        if not exposure_s > 0:
            raise ValueError(f"exposure_s must be > 0, got {exposure_s}")
        # The loop asks for the same star and exposure every frame: computed once.
        key = (self.budget, magnitude_v, exposure_s)
        if key != self._photons_key:
            self._photons = float(self.budget.photons_per_pixel(magnitude_v, exposure_s,
                                                                self.pixels_across))
            self._photons_key = key
        return self._photons

    def reference_image_e(self, magnitude_v: float, exposure_s: float) -> np.ndarray:
        """Noiseless reference image in electrons (N, N)."""
        return self._reference * self.photons_per_pixel(magnitude_v, exposure_s)

    def image_e(self, residual_opd_m, magnitude_v: float, exposure_s: float,
                rng: np.random.Generator | None = None) -> np.ndarray:
        """One camera frame in electrons (N, N).

        Parameters
        ----------
        residual_opd_m : ndarray (n, n)
            OPD at the sensor (after DM correction).
        magnitude_v : float
        exposure_s : float
        rng : numpy.random.Generator, optional
            Source of photon and read noise; None returns the noiseless mean.
        """
        mean_e = self.normalized_image(residual_opd_m)
        mean_e *= self.photons_per_pixel(magnitude_v, exposure_s)
        if rng is None:
            return mean_e
        return self.add_noise(mean_e, rng)

    def add_noise(self, mean_e, rng: np.random.Generator) -> np.ndarray:
        """Poisson photon noise and Gaussian read noise on a mean image (any shape).

        The draws, and so the images, are those of the full-array formula
        (one standard normal per pixel, then Poisson for the dim lit pixels in
        order); only the arithmetic of the two usual cases (no bright pixel and
        every pixel lit: a faint star; every pixel bright: a bright one) skips
        its no-op terms.
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator")
        mean_e = np.asarray(mean_e, dtype=float)
        lowest_e = mean_e.min(initial=np.inf)
        if lowest_e < 0:
            raise ValueError("mean_e must be >= 0")
        # Two reductions settle the usual case (every pixel lit, none bright, no NaN)
        # without the masks: None stands for an all-False ``bright`` and an all-True ``dim``.
        usual = lowest_e > 0 and mean_e.max(initial=0.0) < GAUSSIAN_PHOTON_THRESHOLD_E
        bright = None if usual else mean_e >= GAUSSIAN_PHOTON_THRESHOLD_E
        if bright is not None and bright.all():
            # A bright star's usual case: every pixel's noise is its one normal draw (nothing dim).
            noisy = np.sqrt(mean_e + self.read_noise_e ** 2)
            noisy *= rng.standard_normal(mean_e.shape)
            noisy += mean_e
            return noisy
        if bright is not None and bright.any():
            # One normal draw per pixel carries the read noise and, for a bright pixel,
            # its photon noise too (the sum of two normal variables).
            photon_e = np.where(bright, mean_e, 0.0)
            noisy = photon_e + np.sqrt(photon_e + self.read_noise_e ** 2) * rng.standard_normal(
                mean_e.shape)
            dim = (mean_e > 0) & ~bright
        else:
            noisy = rng.standard_normal(mean_e.shape)
            noisy *= np.sqrt(self.read_noise_e ** 2)
            dim = None if usual else mean_e > 0
        # Dark pixels have no photon noise to draw.
        if dim is None or dim.all():
            noisy += rng.poisson(mean_e)
        else:
            noisy[dim] += rng.poisson(mean_e[dim])
        return noisy
