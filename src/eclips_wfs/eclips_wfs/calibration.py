"""ZWFS calibration: interaction matrix, reconstructor and modal noise covariance.

Signal convention
-----------------
A camera image ``I_e`` (electrons) becomes the signal
``s = I_e * sum(I_ref) / sum(I_e) - I_ref`` on the valid pixels (binned pupil
transmission >= 0.5), with ``I_ref`` the noiseless flat-wavefront image in
normalized units (1 for a fully lit pixel without the dot). Dividing by the
image's own total flux makes the signal independent of the star's magnitude
and exposure, so no photometry is needed at run time.

The interaction matrix ``G`` (Npix x K, normalized intensity per m rms of
mode) is measured by push-pull pokes of ``poke_m`` through the noiseless
camera model: ``G_k = (s(+poke mode_k) - s(-poke mode_k)) / (2 poke)``.

The reconstructor is the least-squares inverse ``(G^T G)^-1 G^T`` taken by SVD,
with modal truncation (singular values below ``rcond`` times the largest are
dropped) and optional Tikhonov damping ``s / (s^2 + (tikhonov s_max)^2)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from eclips_disturbance.pupil import bin_image
from eclips_wfs.detector import ZwfsDetector
from eclips_wfs.noise import ModalNoiseModel, modal_noise_covariance

VALID_PIXEL_FILL = 0.5


def least_squares_reconstructor(interaction_matrix, rcond: float = 1e-6,
                                tikhonov: float = 0.0) -> np.ndarray:
    """Regularised pseudo-inverse (K, Npix) of G (Npix, K) by SVD (see module notes)."""
    g = np.asarray(interaction_matrix, dtype=float)
    if g.ndim != 2:
        raise ValueError(f"interaction_matrix must be (Npix, K), got shape {g.shape}")
    if rcond < 0 or tikhonov < 0:
        raise ValueError("rcond and tikhonov must be >= 0")
    u, sv, vt = np.linalg.svd(g, full_matrices=False)
    keep = sv > rcond * sv[0]
    filt = np.zeros_like(sv)
    filt[keep] = sv[keep] / (sv[keep] ** 2 + (tikhonov * sv[0]) ** 2)
    return (vt.T * filt) @ u.T


@dataclass
class Calibration:
    """A calibrated ZWFS: signal extraction and modal reconstruction.

    Attributes
    ----------
    interaction_matrix : ndarray (Npix, K)
        Signal per m rms of each mode (normalized intensity / m).
    reconstructor : ndarray (K, Npix)
    reference_image : ndarray (N, N)
        Flat-wavefront image, normalized units.
    valid_pixels : ndarray of bool (N, N)
    basis_id, pupil_id : str
    pixels_across : int
    wavelength_m : float
    """

    interaction_matrix: np.ndarray
    reconstructor: np.ndarray
    reference_image: np.ndarray
    valid_pixels: np.ndarray
    basis_id: str
    pupil_id: str
    pixels_across: int
    wavelength_m: float

    @property
    def num_modes(self) -> int:
        return self.interaction_matrix.shape[1]

    def signal(self, image_e) -> np.ndarray:
        """Flux-normalized signal (Npix,) of an image (N, N) in electrons."""
        img, total = self._image_and_flux(image_e)
        return (img * (self.reference_image.sum() / total) - self.reference_image)[self.valid_pixels]

    def _image_and_flux(self, image_e) -> tuple[np.ndarray, float]:
        img = np.asarray(image_e, dtype=float)
        if img.shape != self.reference_image.shape:
            raise ValueError(f"image_e must have shape {self.reference_image.shape}, "
                             f"got {img.shape}")
        total = img.sum()
        if not total > 0:
            raise ValueError("image_e has no flux")
        return img, total

    def reconstruct(self, image_e) -> np.ndarray:
        """Modal coefficients (K,) [m rms] of the wavefront that gave ``image_e``."""
        return self.reconstructor @ self.signal(image_e)

    @cached_property
    def _noise_weights(self) -> tuple[np.ndarray, np.ndarray]:
        squares = np.square(self.reconstructor)
        return squares @ self.reference_image[self.valid_pixels], squares.sum(axis=1)

    def noise_variance_m2(self, image_e, read_noise_e: float) -> np.ndarray:
        """Per-frame variance (K,) [m^2] of :meth:`reconstruct` from the photon and read noise of ``image_e``.

        At ``n = sum(I_e) / sum(I_ref)`` photons per fully lit pixel a pixel's variance is
        ``n I_ref + read_noise_e^2`` [e-^2]; divided by the flux normalisation and taken
        through this reconstructor R (regularised or not) it gives
        ``sum_p R_kp^2 (I_ref_p / n + read_noise_e^2 / n^2)``. The normalisation's own
        common-mode term, of order 1/Npix, is left out. The flux is the image's, so
        the variance follows the star without being told its magnitude.

        Raises
        ------
        ValueError
            If the image has the wrong shape or no flux, or the read noise is negative.
        """
        if not read_noise_e >= 0:
            raise ValueError(f"read_noise_e must be >= 0, got {read_noise_e}")
        photons = self._image_and_flux(image_e)[1] / self.reference_image.sum()
        photon_weight, read_weight = self._noise_weights
        return photon_weight / photons + read_weight * (read_noise_e / photons) ** 2

    def noise_model(self, read_noise_e: float = 1.0, name: str = "zwfs") -> ModalNoiseModel:
        """The modal noise of this reconstructor (``eclips_wfs.noise.ModalNoiseModel``).

        ``zwfs``: each pixel's own photon-plus-read-noise variance; it equals the
        covariance of :meth:`reconstruct` when the reconstructor is
        unregularised and the pixel noise is near uniform (the flux
        normalisation adds only a common-mode term of order 1/Npix).
        """
        return ModalNoiseModel.from_calibration(name, self, read_noise_e=read_noise_e)

    def noise_covariance_m2(self, photons_per_pixel: float, read_noise_e: float = 1.0) -> np.ndarray:
        """Modal noise covariance (K, K) [m^2] at ``photons_per_pixel`` per frame (``zwfs`` model)."""
        model = self.noise_model(read_noise_e)
        return modal_noise_covariance(self.interaction_matrix, model.pixel_noise_var(photons_per_pixel))

    def save(self, path) -> Path:
        """Write to an npz file."""
        path = Path(path)
        np.savez_compressed(path, interaction_matrix=self.interaction_matrix,
                            reconstructor=self.reconstructor, reference_image=self.reference_image,
                            valid_pixels=self.valid_pixels, basis_id=self.basis_id,
                            pupil_id=self.pupil_id, pixels_across=self.pixels_across,
                            wavelength_m=self.wavelength_m)
        return path

    @classmethod
    def load(cls, path) -> "Calibration":
        """Read a file written by :meth:`save`."""
        with np.load(path) as d:  # a path or a file object (a bag's attachment)
            return cls(interaction_matrix=d["interaction_matrix"], reconstructor=d["reconstructor"],
                       reference_image=d["reference_image"], valid_pixels=d["valid_pixels"],
                       basis_id=str(d["basis_id"]), pupil_id=str(d["pupil_id"]),
                       pixels_across=int(d["pixels_across"]), wavelength_m=float(d["wavelength_m"]))


def calibrate(detector: ZwfsDetector, modes_m, basis_id: str, pupil_id: str = "",
              poke_m: float = 1e-9, rcond: float = 1e-6, tikhonov: float = 0.0) -> Calibration:
    """Measure G by push-pull pokes through the noiseless camera model.

    Parameters
    ----------
    detector : ZwfsDetector
    modes_m : ndarray (K, n, n)
        Control modes, OPD of 1 m rms over the pupil mask.
    basis_id, pupil_id : str
        Identifiers stored with the calibration.
    poke_m : float
        Poke amplitude (m rms); 1 nm keeps the ZWFS within 1e-5 of linear.
    rcond, tikhonov : float
        Reconstructor regularisation (see :func:`least_squares_reconstructor`).
    """
    modes = np.asarray(modes_m, dtype=float)
    n = detector.model.grid_size_px
    if modes.ndim != 3 or modes.shape[1:] != (n, n):
        raise ValueError(f"modes_m must be (K, {n}, {n}), got shape {modes.shape}")
    if not poke_m > 0:
        raise ValueError(f"poke_m must be > 0, got {poke_m}")
    reference = detector.reference_normalized()
    valid = bin_image(detector.model.amplitude, detector.pixels_across) >= VALID_PIXEL_FILL
    cal = Calibration(interaction_matrix=np.zeros((int(valid.sum()), len(modes))),
                      reconstructor=np.zeros((len(modes), int(valid.sum()))),
                      reference_image=reference, valid_pixels=valid, basis_id=basis_id,
                      pupil_id=pupil_id, pixels_across=detector.pixels_across,
                      wavelength_m=detector.wavelength_m)
    for k, mode in enumerate(modes):
        push = cal.signal(detector.normalized_image(poke_m * mode))
        pull = cal.signal(detector.normalized_image(-poke_m * mode))
        cal.interaction_matrix[:, k] = (push - pull) / (2 * poke_m)
    cal.reconstructor = least_squares_reconstructor(cal.interaction_matrix, rcond, tikhonov)
    return cal


def plot_calibration(calibration: Calibration, output_dir, photons_per_pixel: float = 1.0,
                     read_noise_e: float = 0.0, num_modes: int = 20) -> list[Path]:
    """Write the paper's Fig. 9 (WFS response per mode) and Fig. 10 (noise covariance) as PNGs.

    The covariance is normalized by its largest diagonal term, so the default
    photon level only sets a scale that cancels.

    Returns
    -------
    list of Path
        ``zwfs_mode_response.png`` and ``zwfs_noise_covariance.png``.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    k = min(num_modes, calibration.num_modes)
    g = calibration.interaction_matrix[:, :k]
    cols = min(k, 5)
    rows = int(np.ceil(k / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.2 * cols, 2.2 * rows), squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if i < k:
            img = np.full(calibration.valid_pixels.shape, np.nan)
            img[calibration.valid_pixels] = g[:, i] * 1e-11  # response to 10 pm rms
            lim = np.nanmax(np.abs(img))
            ax.imshow(img, cmap="RdBu_r", vmin=-lim, vmax=lim, origin="lower")
            ax.set_title(f"mode {i + 1}", fontsize=8)
    fig.suptitle(f"ZWFS signal (normalized intensity) for 10 pm rms of each mode, "
                 f"{calibration.pixels_across} px")
    response_path = out / "zwfs_mode_response.png"
    fig.savefig(response_path, dpi=100)
    plt.close(fig)

    cov = calibration.noise_covariance_m2(photons_per_pixel, read_noise_e)[:k, :k]
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(cov / np.abs(np.diag(cov)).max(), cmap="RdBu_r", vmin=-1, vmax=1)
    fig.colorbar(im, ax=ax)
    ax.set_title(f"modal noise covariance, first {k} modes")
    ax.set_xlabel("mode")
    ax.set_ylabel("mode")
    cov_path = out / "zwfs_noise_covariance.png"
    fig.savefig(cov_path, dpi=100)
    plt.close(fig)
    return [response_path, cov_path]
