"""The telescope source: replays an OPD series at the loop rate.

The series (a synthetic `ModalSeries`, or a bag) is sampled at its own rate,
e.g. 400 Hz; the loop runs at ``rate_hz`` (100 Hz, 1 kHz...). Loop frame k
shows the series at series time ``t_k = offset + k * speed / rate_hz``.
Everything works on modal coefficients where the series has a modal form
(synthetic series, bags whose stored basis is complete) and on pupil-pixel
time series otherwise.

Resampling is band-limited (`scipy.signal.resample_poly`, polyphase FIR):

* `TelescopeSource.opd_m` is the instantaneous OPD, low-passed at the lower of
  the two Nyquist frequencies: replayed at 1 kHz from 400 Hz its spectrum is
  the source's below 200 Hz and empty above (a 400 Hz series says nothing
  there; generate the synthetic sample at the loop rate to extend its power
  laws instead); replayed at 100 Hz it is the source's below 50 Hz.
* `TelescopeSource.exposure_averaged_opd_m` is the boxcar mean of the
  (series-band-limited) OPD over ``[t_k - exposure, t_k]``, the paper's
  H_WFS = sinc(pi f T) exp(-i pi f T) applied to the series, then sampled at
  the loop times without further filtering: a WFS integrating at 100 Hz does
  see the 50-200 Hz content folded back.

In ``"loop"`` mode the series repeats (the synthetic series are periodic by
construction); the boxcar is applied on that periodic extension in both modes,
so the first exposure of a ``"once"`` replay starting at 0 takes its earlier
part from the series end. The start offset is rounded to the nearest sample of
the loop stream.

A modal frame is one product of the (pupil pixels x K) synthesis matrix with
the frame's K coefficients. In a running loop that matrix is read from memory,
not cache, every frame (3.6 MB in float64 for 40 modes on the 128 px grid:
0.44 ms of the composed lockstep frame, ``benchmarks/profile_frame.py``), so by
default it is held and multiplied in float32 (``synthesis_dtype``), half the
bytes. The static map is added in float64. Each pixel's rounding is then below
gamma_(K+2) * sum_i |s_i c_i| (`synthesis_rounding_bound_m`; u = 2^-24),
2.5e-6 of the sum of the pixel's terms for 40 modes; ``tests/test_frame_compute.py``
holds frames of a series to it. ``benchmarks/bench_synthesis_precision.py``
measures the error and the time of both, ``benchmarks/bench_frame_compute.py``
what float32 frames do to the WFS images and the truths.

Even in float32 a matrix-vector product per frame reads the whole matrix for
2 K flops a pixel, and in a running loop it comes from memory. With
``synthesis_block_frames`` B > 1 a frame's map comes from a block of B
consecutive frames synthesised in one matrix-matrix product (frames
``B j .. B j + B - 1``, whichever of them is asked for first), so the matrix
is read once per B frames. A frame's value then depends only on its block,
not on the order frames are asked for; it may differ from the one-frame
product in the last bits (both are within the bound above). While a block's
frames are read, a worker thread synthesises the next block (numpy releases
the GIL in the product and the copies), so a series read in order finds it
made, off the thread that publishes the frames.
``benchmarks/bench_synthesis_precision.py`` times both.
"""
from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path

import numpy as np
import scipy.signal

from . import bags
from .pca import PcaBasis
from .synthetic import ModalSeries

MODES = ("loop", "once")
SYNTHESIS_DTYPES = ("float32", "float64")
# A basis reproduces the bag's frames when it leaves out less than this share.
_COMPLETE_BASIS_RESIDUAL = 1e-12
# FIR half length per unit of max(up, down): 4x resample_poly's default, so
# the passband stays flat (< 1 %) to about 90 % of the lower Nyquist frequency.
_FIR_HALF_LENGTH = 40
_FIR_KAISER_BETA = 8.0


def synthesis_rounding_bound_m(synthesis_m: np.ndarray, coefficients: np.ndarray, dtype: str) -> np.ndarray:
    """Bound on each pixel's rounding error when a frame is synthesised in ``dtype``.

    gamma_(K+2) sum_i |s_i c_i| with gamma_n = n u / (1 - n u) and u the unit
    roundoff of ``dtype``: a dot product of K terms rounded in ``dtype`` from
    inputs rounded to it (Higham, Accuracy and Stability of Numerical
    Algorithms, 2nd ed., section 3.1). The float64 addition of the static map
    adds at most one float64 rounding of the result.

    Parameters
    ----------
    synthesis_m : ndarray, shape (P, K)
        Mode maps over the pixels, as `TelescopeSource.synthesis_matrix`.
    coefficients : ndarray, shape (K,)
    dtype : {"float32", "float64"}

    Returns
    -------
    ndarray, shape (P,)
        Bound [m] for each pixel.
    """
    u = np.finfo(dtype).eps / 2
    n = len(coefficients) + 2
    return n * u / (1 - n * u) * (np.abs(synthesis_m) @ np.abs(coefficients))


class TelescopeSource:
    """OPD frames of a telescope series at the loop rate.

    Build it with `from_series` or `from_bag`.

    Parameters
    ----------
    coefficients : ndarray, shape (T, K)
        Series at its own rate, on the synthesis basis (modal coefficients [m]
        or pupil-pixel OPD [m]).
    synthesis_m : ndarray, shape (K, n, n), or None
        Maps of the K coefficients; None when the coefficients are the pixels
        of ``mask`` themselves.
    mask : ndarray of bool, shape (n, n)
        Pupil pixels.
    mean_opd_m : ndarray, shape (n, n)
        Static map added to every frame.
    series_rate_hz, rate_hz : float
        Series rate and loop rate.
    mode : {"loop", "once"}
        Repeat the series or stop at its end.
    offset_s : float
        Series time of loop frame 0.
    speed : float
        Series seconds per loop second.
    basis : PcaBasis, optional
        Basis of the true modal coefficients.
    to_basis : (ndarray (K, Kb), ndarray (Kb,)), optional
        Affine map from synthesis coefficients to ``basis`` coefficients.
    synthesis_dtype : {"float32", "float64"}
        Arithmetic of the modal synthesis (see the module's notes); frames are
        float64 either way.
    synthesis_block_frames : int
        Frames of a modal series synthesised together by `opd_m` and
        `exposure_averaged_opd_m` (see the module's notes); 1: each on its own.

    Attributes
    ----------
    synthesis_rounding_m : float
        `synthesis_rounding_bound_m` of the worst pixel with every mode at its
        largest magnitude in the series and its loop stream [m]: what the
        rounding can reach (0 for a pixel series).
    dynamic_rms_m : float
        rms over the pupil and the loop stream of the OPD less its static map [m]
        (0 for a pixel series), the scale to hold ``synthesis_rounding_m`` against.
    """

    def __init__(self, coefficients: np.ndarray, synthesis_m: np.ndarray | None,
                 mask: np.ndarray, mean_opd_m: np.ndarray, series_rate_hz: float,
                 rate_hz: float, mode: str = "loop", offset_s: float = 0.0, speed: float = 1.0,
                 basis: PcaBasis | None = None,
                 to_basis: tuple[np.ndarray, np.ndarray] | None = None,
                 synthesis_dtype: str = "float32", synthesis_block_frames: int = 1) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if synthesis_dtype not in SYNTHESIS_DTYPES:
            raise ValueError(f"synthesis_dtype must be one of {SYNTHESIS_DTYPES}, got {synthesis_dtype!r}")
        if not (isinstance(synthesis_block_frames, (int, np.integer)) and synthesis_block_frames >= 1):
            raise ValueError(f"synthesis_block_frames must be an integer >= 1, got {synthesis_block_frames!r}")
        duration_s = coefficients.shape[0] / series_rate_hz
        if not 0 <= offset_s < duration_s:
            raise ValueError(f"offset_s must be in [0, {duration_s}) s, got {offset_s}")
        self.rate_hz = float(rate_hz)
        self.series_rate_hz = float(series_rate_hz)
        self.mode = mode
        self.speed = float(speed)
        self.basis = basis
        self.mask = mask
        self.mean_opd_m = mean_opd_m
        self._coefficients = coefficients
        # (P, K) over the mask pixels, contiguous: one gemv per frame.
        self._synthesis = (None if synthesis_m is None
                           else np.ascontiguousarray(synthesis_m[:, mask].T, dtype=synthesis_dtype))
        # Integer indices of the mask and its pixels of the static map: a frame is
        # one scatter of (mean + synthesis) into a copy of the map, 5x faster than
        # boolean-mask indexing.
        self._pixels = np.flatnonzero(mask)
        self._mean_pixels_m = np.asarray(mean_opd_m, dtype=float).reshape(-1)[self._pixels]
        self._to_basis = to_basis
        # Loop frames sample the series at rate_hz / speed in series time.
        ratio = (Fraction(self.rate_hz).limit_denominator(10**6) / Fraction(self.speed).limit_denominator(10**6)
                 / Fraction(self.series_rate_hz).limit_denominator(10**6))
        self._up, self._down = ratio.numerator, ratio.denominator
        self._period_frames = coefficients.shape[0] * self._up // self._down
        self._start = int(round(offset_s * self.rate_hz / self.speed))
        self._stream = self._resample(coefficients, anti_alias=True)
        self.synthesis_rounding_m = 0.0
        self.dynamic_rms_m = 0.0
        if self._synthesis is not None:
            largest = np.maximum(np.abs(coefficients).max(axis=0), np.abs(self._stream).max(axis=0))
            self.synthesis_rounding_m = float(synthesis_rounding_bound_m(self._synthesis, largest,
                                                                         synthesis_dtype).max())
            # rms over the pupil and the loop stream of the OPD less its static map: c^T (S^T S / P) c.
            gram = self._synthesis.T.astype(float) @ self._synthesis.astype(float) / self._synthesis.shape[0]
            self.dynamic_rms_m = math.sqrt(float(np.mean(np.sum((self._stream @ gram) * self._stream, axis=1))))
        self._exposure_streams: dict[float, np.ndarray] = {}
        self.synthesis_block_frames = int(synthesis_block_frames)
        # (exposure_s, first frame) of the block held, and its (B, n, n) maps; the next block's
        # future, synthesised by the worker thread while this one is read.
        self._block_key: tuple[float, int] | None = None
        self._block_maps_m = np.empty((0,) + mask.shape)
        self._ahead: dict[tuple[float, int], Future] = {}
        self._worker: ThreadPoolExecutor | None = None

    @classmethod
    def from_series(cls, series: ModalSeries, rate_hz: float, *, basis: PcaBasis | None = None,
                    mode: str = "loop", offset_s: float = 0.0, speed: float = 1.0,
                    synthesis_dtype: str = "float32", synthesis_block_frames: int = 1) -> "TelescopeSource":
        """Replay a `ModalSeries`; true coefficients are on ``basis`` if given."""
        mask = series.pupil.mask
        to_basis = None
        if basis is not None:
            to_basis = _affine_to_basis(series.modes_m[:, mask], basis)
        return cls(series.coefficients_m, series.modes_m, mask, np.zeros(mask.shape),
                   series.rate_hz, rate_hz, mode, offset_s, speed, basis, to_basis, synthesis_dtype,
                   synthesis_block_frames)

    @classmethod
    def from_bag(cls, path: str | Path, rate_hz: float, *, mode: str = "loop",
                 offset_s: float = 0.0, speed: float = 1.0, synthesis_dtype: str = "float32",
                 synthesis_block_frames: int = 1) -> "TelescopeSource":
        """Replay a bag written by `bags.write_opd_bag`.

        When the bag's basis is complete and holds the coefficients of every
        frame, the replay is modal (the frames are not read); otherwise the
        pupil pixels of all frames are loaded.
        """
        basis = bags.load_basis(path)
        num_frames = bags.bag_message_count(path)
        if (basis is not None and basis.residual_fraction < _COMPLETE_BASIS_RESIDUAL
                and basis.coefficients_m.shape[0] == num_frames):
            return cls(basis.coefficients_m, basis.modes_m, basis.mask, basis.mean_opd_m,
                       basis.rate_hz, rate_hz, mode, offset_s, speed, basis,
                       (np.eye(basis.num_modes), np.zeros(basis.num_modes)), synthesis_dtype,
                       synthesis_block_frames)
        stamps_ns, cube = bags.read_opd_cube(path)
        if num_frames < 2:
            raise ValueError(f"bag {path} holds {num_frames} frames; replay needs at least 2")
        series_rate_hz = 1e9 * (num_frames - 1) / (stamps_ns[-1] - stamps_ns[0])
        mask = basis.mask if basis is not None else np.any(cube != 0, axis=0)
        pixels = cube[:, mask]
        del cube
        to_basis = None if basis is None else _affine_to_basis(None, basis)
        return cls(pixels, None, mask, np.zeros(mask.shape), series_rate_hz, rate_hz,
                   mode, offset_s, speed, basis, to_basis)

    @property
    def synthesis_matrix(self) -> np.ndarray | None:
        """Mode maps over the mask pixels (P, K), in ``synthesis_dtype``; None for a pixel series."""
        return self._synthesis

    @property
    def period_frames(self) -> int:
        """Loop frames in one period of the series."""
        return self._period_frames

    @property
    def num_frames(self) -> int | None:
        """Frames a ``"once"`` replay gives; None (endless) in ``"loop"`` mode."""
        return None if self.mode == "loop" else self._period_frames - self._start

    def series_time_s(self, k: int) -> float:
        """Series time shown by loop frame ``k``."""
        return self._index(k) * self.speed / self.rate_hz

    def opd_m(self, k: int) -> np.ndarray:
        """Instantaneous OPD (n, n) [m] of loop frame ``k``."""
        return self.frame_opd_m(k)

    def exposure_averaged_opd_m(self, k: int, exposure_s: float) -> np.ndarray:
        """Mean OPD (n, n) [m] over the ``exposure_s`` (loop time) ending at frame ``k``."""
        return self.frame_opd_m(k, exposure_s)

    def frame_opd_m(self, k: int, exposure_s: float = 0.0) -> np.ndarray:
        """OPD (n, n) [m] of loop frame ``k``: instantaneous (``exposure_s`` 0) or exposure-averaged.

        Synthesised ``synthesis_block_frames`` frames at a time (module notes); a
        block's frames are read-only views of its maps.
        """
        if self._synthesis is None or self.synthesis_block_frames == 1:
            return self.synthesise(self.coefficients(k, exposure_s))
        self._index(k)  # refuses a frame past a "once" series' end, as coefficients() does
        first = k - k % self.synthesis_block_frames
        if self._block_key != (exposure_s, first):
            key = (exposure_s, first)
            ahead = self._ahead.pop(key, None)
            self._ahead.clear()
            self._block_maps_m = (ahead.result() if ahead is not None
                                  else self._synthesise_block(self._block_coefficients(key)))
            self._block_key = key
            self._synthesise_ahead((exposure_s, first + self.synthesis_block_frames))
        return self._block_maps_m[k - first]

    def _block_coefficients(self, key: tuple[float, int]) -> np.ndarray:
        """Synthesis coefficients (B, K) of the block ``key`` = (exposure_s, first frame)."""
        exposure_s, first = key
        stop = first + self.synthesis_block_frames
        if self.num_frames is not None:
            stop = min(stop, self.num_frames)
        block = self._loop_stream(exposure_s)[[self._index(j) for j in range(first, stop)]]
        return block.astype(self._synthesis.dtype)

    def _synthesise_block(self, coefficients: np.ndarray) -> np.ndarray:
        """Read-only maps (B, n, n) of a block's coefficients (B, K).

        Reads only what never changes after construction: safe on the worker thread.
        """
        maps_m = self._map_of(coefficients @ self._synthesis.T)
        maps_m.flags.writeable = False
        return maps_m

    def _synthesise_ahead(self, key: tuple[float, int]) -> None:
        """Start the block ``key`` on the worker thread, where a series read in order asks for it next."""
        if self.num_frames is not None and key[1] >= self.num_frames:
            return
        if self._worker is None:
            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="telescope-synthesis")
        # The coefficients are gathered on this thread: the exposure stream is computed and
        # cached on first use, which the worker must not race.
        self._ahead[key] = self._worker.submit(self._synthesise_block, self._block_coefficients(key))

    def coefficients(self, k: int, exposure_s: float = 0.0) -> np.ndarray:
        """Synthesis coefficients (K,) of frame ``k``: instantaneous, or averaged over ``exposure_s`` > 0."""
        return self._loop_stream(exposure_s)[self._index(k)]

    def _loop_stream(self, exposure_s: float) -> np.ndarray:
        """Loop-rate synthesis coefficients of one period: instantaneous (0) or exposure-averaged."""
        return self._stream if exposure_s == 0 else self._exposure_stream(exposure_s)

    def synthesise(self, coefficients: np.ndarray) -> np.ndarray:
        """OPD map (n, n) [m] of synthesis coefficients (K,) (`coefficients`)."""
        return self._map_of(coefficients if self._synthesis is None
                            else self._synthesis @ np.asarray(coefficients, dtype=self._synthesis.dtype))

    def _map_of(self, pixels_m: np.ndarray) -> np.ndarray:
        """Maps (..., n, n): the static map with the synthesised ``pixels_m`` (..., P) added on the mask."""
        opd_m = np.empty(pixels_m.shape[:-1] + self.mask.shape)
        opd_m[...] = self.mean_opd_m
        opd_m.reshape(pixels_m.shape[:-1] + (-1,))[..., self._pixels] = self._mean_pixels_m + pixels_m
        return opd_m

    def projection_onto(self, basis: PcaBasis) -> tuple[np.ndarray, np.ndarray] | None:
        """Matrix (K, Kb) and offset (Kb,) giving a frame's projection on ``basis`` from its coefficients.

        ``coefficients @ matrix + offset`` is ``basis.project(synthesise(coefficients),
        remove_mean=False)`` (to rounding), for a 40 x 40 product instead of a
        projection of every pupil pixel. None where the series is not modal
        (its coefficients are the pixels: no saving) or the basis is of another grid.
        """
        if self._synthesis is None or basis.mask.shape != self.mask.shape:
            return None
        maps_m = np.zeros((self._synthesis.shape[1], self.mask.size))
        maps_m[:, self._pixels] = self._synthesis.T
        matrix = basis.project(maps_m.reshape(-1, *self.mask.shape), remove_mean=False)
        offset = basis.project(self.synthesise(np.zeros(self._synthesis.shape[1])), remove_mean=False)
        return matrix, offset

    def true_coefficients_m(self, k: int) -> np.ndarray:
        """Coefficients (Kb,) of frame ``k`` on the basis [m rms]."""
        return self._on_basis(self._stream[self._index(k)])

    def exposure_averaged_coefficients_m(self, k: int, exposure_s: float) -> np.ndarray:
        """Basis coefficients (Kb,) of `exposure_averaged_opd_m`."""
        return self._on_basis(self._exposure_stream(exposure_s)[self._index(k)])

    def stream_coefficients(self, start: int, stop: int) -> np.ndarray:
        """Synthesis coefficients of loop frames ``start:stop`` (for spectra and checks)."""
        return self._stream[[self._index(k) for k in range(start, stop)]]

    def _index(self, k: int) -> int:
        if k < 0:
            raise IndexError(f"frame index must be >= 0, got {k}")
        j = self._start + k
        if self.mode == "loop":
            return j % self._period_frames
        if j >= self._period_frames:
            raise IndexError(f"frame {k} is past the end of the series ({self.num_frames} frames)")
        return j

    def _on_basis(self, coefficients: np.ndarray) -> np.ndarray:
        if self._to_basis is None:
            raise ValueError("no basis is known for this source: pass basis= to from_series")
        matrix, offset = self._to_basis
        return coefficients @ matrix + offset

    def _exposure_stream(self, exposure_s: float) -> np.ndarray:
        if not exposure_s > 0:
            raise ValueError(f"exposure_s must be > 0, got {exposure_s}")
        if exposure_s not in self._exposure_streams:
            # Boxcar over [t - e, t] of the periodic series: H = sinc(f e) exp(-i pi f e).
            window_s = exposure_s * self.speed
            num = self._coefficients.shape[0]
            f_hz = np.fft.rfftfreq(num, 1.0 / self.series_rate_hz)
            transfer = np.sinc(f_hz * window_s) * np.exp(-1j * np.pi * f_hz * window_s)
            averaged = np.fft.irfft(np.fft.rfft(self._coefficients, axis=0) * transfer[:, None],
                                    n=num, axis=0)
            self._exposure_streams[exposure_s] = self._resample(averaged, anti_alias=False)
        return self._exposure_streams[exposure_s]

    def _resample(self, x: np.ndarray, anti_alias: bool) -> np.ndarray:
        """Series-rate (T, K) -> one period of loop-rate samples (T up / down, K)."""
        up, down = self._up, self._down
        # Anti-aliasing cuts at the lower Nyquist frequency; without it, the
        # interpolation cuts at the series' Nyquist frequency and plain sampling follows.
        rate_factor = max(up, down) if anti_alias else up
        half_length = _FIR_HALF_LENGTH * rate_factor
        # Periodic padding covering the FIR (half_length taps at the up-sampled
        # rate), a multiple of down so that series sample 0 lands on an output sample.
        pad = down * math.ceil((half_length / up + 2) / down)
        padded = np.pad(x, ((pad, pad), (0, 0)), mode="wrap")
        if rate_factor == 1:  # same rate, or plain sampling of series samples
            y = padded[::down]
        else:
            fir = scipy.signal.firwin(2 * half_length + 1, 1.0 / rate_factor,
                                      window=("kaiser", _FIR_KAISER_BETA))
            y = scipy.signal.resample_poly(padded, up, down if anti_alias else 1, axis=0,
                                           window=fir)[::1 if anti_alias else down]
        first = pad * up // down
        return np.ascontiguousarray(y[first:first + self._period_frames])


def _affine_to_basis(synthesis_pixels: np.ndarray | None,
                     basis: PcaBasis) -> tuple[np.ndarray, np.ndarray]:
    """(K, Kb) matrix and (Kb,) offset projecting synthesis coefficients on a
    basis; ``synthesis_pixels`` (K, P) None means the coefficients are pixels."""
    projector = basis.modes_m[:, basis.mask].T / basis.mask.sum()
    matrix = projector if synthesis_pixels is None else synthesis_pixels @ projector
    return matrix, -basis.mean_opd_m[basis.mask] @ projector
