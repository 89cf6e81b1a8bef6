"""Transfer functions of the single-mode AO loop (the paper's section 3.2).

Conventions (docs/analytic_model.md)
-----------------------------------
* Laplace variable ``p = 2 i pi f``, frame period ``T = 1 / rate_hz`` and
  ``z = exp(p T)``; every function is vectorised over ``f_hz``.
* WFS (boxcar) and DAC (zero-order hold): ``(1 - exp(-pT)) / (pT)``, which
  equals ``sinc(pi f T) exp(-i pi f T)`` with ``sinc(x) = sin(x)/x``.
* Pure delay ``exp(-p tau)``, ``tau = delay_frames T`` (1.5 frames by default,
  as the paper), *in addition to* the half-frame lags of the WFS and DAC.
* Controller sign convention (the paper's time-domain recursion)::

      C_k = sum_{n>=1} b_n C_{k-n} + sum_{m>=0} a_m M_{k-m}
      H_con(z) = sum_m a_m z^-m / (1 - sum_n b_n z^-n)

  so the integrator ``g / (1 - z^-1)`` is ``a = [g]``, ``b = [+1]``.
* Open loop ``H_ol = H_WFS H_con H_tau H_DAC``; rejection ``H = 1/(1 + H_ol)``;
  measurement noise added after the WFS gives
  ``H_N = -H_con H_tau H_DAC / (1 + H_ol) = -(H_ol / (1 + H_ol)) / H_WFS``.
  Both are evaluated as ``B / (B + P A)`` with ``H_con = A/B`` so that the
  integrator's pole at f = 0 gives exact zeros rather than inf/inf.
* Discrete-time model for stability: the WFS averages frame k over
  [(k-1)T, kT] and the DAC holds command c_j over [jT + tau, (j+1)T + tau);
  with ``tau = (n + alpha) T`` the sampled loop is exactly
  ``M_k = (1 - alpha) c_{k-n-1} + alpha c_{k-n-2}`` (1.5 frames: half of each
  of c_{k-2}, c_{k-3}: the half frame is carried by the WFS/ZOH overlap).
  Closed-loop poles are the roots of ``B(z^-1) + P(z^-1) A(z^-1)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.linalg import solve_discrete_lyapunov
from scipy.optimize import brentq
from scipy.signal import tf2ss

from eclips_common import table1


@dataclass(frozen=True)
class LoopModel:
    """Sampling and latency of the loop.

    Attributes
    ----------
    rate_hz : float
        Loop (and WFS frame) rate; the WFS exposes for the whole frame.
    delay_frames : float
        Pure delay ``tau / T`` (readout plus computation), added to the WFS
        boxcar and DAC hold. 1.5 frames as the paper.
    """

    rate_hz: float
    delay_frames: float = table1.DELAY_FRAMES

    def __post_init__(self):
        if not np.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ValueError(f"LoopModel.rate_hz must be finite and > 0, got {self.rate_hz}")
        if not np.isfinite(self.delay_frames) or self.delay_frames < 0:
            raise ValueError(f"LoopModel.delay_frames must be finite and >= 0, "
                             f"got {self.delay_frames}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def delay_s(self) -> float:
        return self.delay_frames * self.period_s

    @property
    def nyquist_hz(self) -> float:
        return 0.5 * self.rate_hz

    def discrete_plant(self) -> np.ndarray:
        """Sampled WFS-delay-DAC response, coefficients of ascending powers of z^-1."""
        whole = int(np.floor(self.delay_frames))
        frac = self.delay_frames - whole
        return np.concatenate([np.zeros(whole + 1), [1.0 - frac, frac]])


def _laplace(f_hz):
    return 2j * np.pi * np.asarray(f_hz, dtype=float)


def wfs_tf(f_hz, period_s: float):
    """Boxcar average over one frame, ``(1 - e^{-pT})/(pT)``; 1 at f = 0."""
    f = np.asarray(f_hz, dtype=float)
    # np.sinc(x) = sin(pi x)/(pi x): the closed form avoids 0/0 at f = 0.
    return np.sinc(f * period_s) * np.exp(-1j * np.pi * f * period_s)


def zoh_tf(f_hz, period_s: float):
    """DAC zero-order hold over one frame (same form as the WFS boxcar)."""
    return wfs_tf(f_hz, period_s)


def delay_tf(f_hz, delay_s: float):
    """Pure delay ``exp(-p tau)``."""
    return np.exp(-_laplace(f_hz) * delay_s)


def _z_inverse(f_hz, period_s: float):
    return np.exp(-_laplace(f_hz) * period_s)


def _validate_arma(a, b):
    a = np.atleast_1d(np.asarray(a, dtype=float))
    b = np.atleast_1d(np.asarray(b, dtype=float))
    if a.ndim != 1 or a.size < 1 or b.ndim != 1:
        raise ValueError(f"controller a must be 1-D non-empty and b 1-D, got {a.shape}, {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("controller coefficients a, b must be finite")
    return a, b


def controller_polynomials(a, b):
    """Numerator ``A`` and denominator ``B = 1 - sum b_n x^n`` in ascending powers of z^-1."""
    a, b = _validate_arma(a, b)
    return a, np.concatenate([[1.0], -b])


def controller_tf(f_hz, period_s: float, a, b):
    """``H_con = sum a_m z^-m / (1 - sum b_n z^-n)`` at ``z = exp(2 i pi f T)``."""
    num, den = controller_polynomials(a, b)
    zinv = _z_inverse(f_hz, period_s)
    return npoly.polyval(zinv, num) / npoly.polyval(zinv, den)


def integrator_tf(f_hz, period_s: float, gain: float):
    """``g / (1 - z^-1)``: the ARMA controller with ``a = [g]``, ``b = [1]``."""
    return controller_tf(f_hz, period_s, [gain], [1.0])


def plant_tf(f_hz, loop: LoopModel):
    """Everything in the loop but the controller: ``H_WFS H_tau H_DAC``."""
    return (wfs_tf(f_hz, loop.period_s) * delay_tf(f_hz, loop.delay_s)
            * zoh_tf(f_hz, loop.period_s))


def open_loop_tf(f_hz, loop: LoopModel, a, b):
    """``H_ol = H_WFS H_con H_tau H_DAC``."""
    return plant_tf(f_hz, loop) * controller_tf(f_hz, loop.period_s, a, b)


class LoopResponse:
    """Controller-independent factors of the loop on a fixed frequency grid.

    Precomputing ``z^-1``, ``H_WFS`` and ``H_tau H_DAC`` once lets optimisers
    evaluate many controllers on the same grid cheaply.
    """

    def __init__(self, f_hz, loop: LoopModel):
        self.f_hz = np.asarray(f_hz, dtype=float)
        self.loop = loop
        self.z_inverse = _z_inverse(self.f_hz, loop.period_s)
        self.wfs = wfs_tf(self.f_hz, loop.period_s)
        self.after_wfs = delay_tf(self.f_hz, loop.delay_s) * zoh_tf(self.f_hz, loop.period_s)

    def tfs(self, a, b):
        """Rejection ``H = 1/(1+H_ol)`` and noise ``H_N = -H_con H_tau H_DAC/(1+H_ol)``."""
        num, den = controller_polynomials(a, b)
        a_z = npoly.polyval(self.z_inverse, num)
        b_z = npoly.polyval(self.z_inverse, den)
        char = b_z + self.wfs * self.after_wfs * a_z
        return _closed_loop_ratios(b_z, -self.after_wfs * a_z, char)

    def tfs_and_gradients(self, a, b):
        """``H``, ``H_N`` and their derivatives with respect to ``(a_0..a_q, b_1..b_p)``.

        With ``x = z^-1``, ``C = B + W A`` (``W = H_WFS H_tau H_DAC``):
        ``dH/da_m = -x^m W B / C^2``, ``dH/db_n = -x^n W A / C^2``,
        ``dH_N/da_m = -x^m V B / C^2``, ``dH_N/db_n = -x^n V A / C^2``
        (``V = H_tau H_DAC``). Gradients have shape (q+1+p, F).
        Assumes ``C`` does not vanish on the grid (any controller with a_0 > 0).
        """
        num, den = controller_polynomials(a, b)
        powers = self.z_inverse[None, :] ** np.arange(max(num.size, den.size))[:, None]
        # Multiply-and-sum rather than ``num @ powers``: numpy's real @ complex
        # matmul takes a slow generic path (~10 ms here against 20 us).
        a_z = np.sum(num[:, None] * powers[:num.size], axis=0)
        b_z = np.sum(den[:, None] * powers[:den.size], axis=0)
        plant = self.wfs * self.after_wfs
        inv_char = 1.0 / (b_z + plant * a_z)
        common = -inv_char ** 2
        x_a = powers[:num.size]
        x_b = powers[1:den.size]
        d_rejection = np.concatenate([x_a * (plant * b_z * common), x_b * (plant * a_z * common)])
        d_noise = np.concatenate([x_a * (self.after_wfs * b_z * common),
                                  x_b * (self.after_wfs * a_z * common)])
        return b_z * inv_char, -self.after_wfs * a_z * inv_char, d_rejection, d_noise


def loop_tfs(f_hz, loop: LoopModel, a, b):
    """Rejection ``H = 1/(1+H_ol)`` and noise ``H_N = -H_con H_tau H_DAC/(1+H_ol)``.

    Returns
    -------
    rejection, noise : ndarray of complex, shape of ``f_hz``
    """
    return LoopResponse(f_hz, loop).tfs(a, b)


def _closed_loop_ratios(b_z, noise_num, char):
    """``b_z / char`` and ``noise_num / char``; where ``char`` vanishes (a zero-gain
    integrator at f = 0, i.e. an open loop) the limits are 1 and 0."""
    open_loop = char == 0
    safe = np.where(open_loop, 1.0, char)
    return np.where(open_loop, 1.0, b_z / safe), np.where(open_loop, 0.0, noise_num / safe)


def rejection_tf(f_hz, loop: LoopModel, a, b):
    """Rejection transfer function ``1 / (1 + H_ol)``."""
    return loop_tfs(f_hz, loop, a, b)[0]


def noise_tf(f_hz, loop: LoopModel, a, b):
    """Noise transfer function ``-H_con H_tau H_DAC / (1 + H_ol)``."""
    return loop_tfs(f_hz, loop, a, b)[1]


def integrator_loop_power(f_hz, loop: LoopModel, gains):
    """``|H|^2`` and ``|H_N|^2`` of the integrator for many gains at once.

    Parameters
    ----------
    f_hz : array_like, shape (F,), or LoopResponse
        Frequencies, or a precomputed response (then ``loop`` is its loop).
    gains : array_like, shape (G,)

    Returns
    -------
    rejection_sq, noise_sq : ndarray, shape (G, F)
    """
    response = f_hz if isinstance(f_hz, LoopResponse) else LoopResponse(f_hz, loop)
    g = np.asarray(gains, dtype=float)[:, None]
    b_z = 1.0 - response.z_inverse[None, :]
    after_wfs = response.after_wfs[None, :]
    rejection, noise = _closed_loop_ratios(b_z, after_wfs * g,
                                           b_z + response.wfs[None, :] * after_wfs * g)
    return np.abs(rejection) ** 2, np.abs(noise) ** 2


def characteristic_polynomial(loop: LoopModel, a, b) -> np.ndarray:
    """``B(x) + P(x) A(x)`` in ascending powers of ``x = z^-1`` (discrete model)."""
    num, den = controller_polynomials(a, b)
    return npoly.polyadd(den, npoly.polymul(loop.discrete_plant(), num))


def closed_loop_poles(loop: LoopModel, a, b) -> np.ndarray:
    """Closed-loop poles in the z plane of the sampled loop.

    ``z^N D(1/z)`` has the ascending-in-x coefficients of ``D`` as its
    descending-in-z coefficients, which is the order ``np.roots`` takes.
    """
    return np.roots(characteristic_polynomial(loop, a, b))


def pole_radius(loop: LoopModel, a, b) -> float:
    """Largest closed-loop pole modulus (stable when < 1)."""
    poles = closed_loop_poles(loop, a, b)
    return float(np.max(np.abs(poles))) if poles.size else 0.0


def measurement_noise_gain(loop: LoopModel, a, b) -> float:
    """Variance of the measured residual per unit variance of white measurement noise (sampled loop).

    Measurement noise ``n`` enters the loop's measurement ``M = POL - P C`` and the
    controller feeds it back: ``M = S n`` with the sensitivity ``S = B / (B + P A)``
    (ascending powers of ``z^-1``). The gain is the squared H2 norm of ``S``,
    ``sum_k s_k^2`` over its impulse response, from the discrete Lyapunov equation
    of a state-space form (exact, no truncated response): 1 for an open loop, above
    1 for any feedback, and without bound as a pole nears the unit circle.

    Raises
    ------
    ValueError
        For a closed loop that is not stable (the variance is infinite).
    """
    num, sensitivity_num = controller_polynomials(a, b)
    if not np.any(num):
        return 1.0
    if not is_stable(loop, a, b):
        raise ValueError(f"controller a = {np.ravel(a).tolist()}, b = {np.ravel(b).tolist()}: the closed loop "
                         f"is not stable, its measurement noise gain is infinite")
    char = characteristic_polynomial(loop, a, b)
    # Equal lengths (either may be the longer: numpy trims trailing zeros, e.g. of b = [1, 0]): the
    # ascending-in-z^-1 coefficients are then the descending-in-z ones tf2ss takes.
    size = max(sensitivity_num.size, char.size)
    state, inputs, outputs, direct = tf2ss(np.pad(sensitivity_num, (0, size - sensitivity_num.size)),
                                           np.pad(char, (0, size - char.size)))
    if state.size == 0:
        return float(direct[0, 0] ** 2)
    gramian = solve_discrete_lyapunov(state, inputs @ inputs.T)
    return float((outputs @ gramian @ outputs.T)[0, 0] + direct[0, 0] ** 2)


def is_stable(loop: LoopModel, a, b, margin: float = 0.0) -> bool:
    """True when every closed-loop pole lies inside the circle of radius ``1 - margin``."""
    return pole_radius(loop, a, b) < 1.0 - margin


def nyquist_crossover_hz(loop: LoopModel) -> float:
    """Frequency where the integrator's open-loop phase first crosses -180 deg.

    The phase of ``H_ol / g`` is ``-pi/2 - pi f (T + 2 tau)`` below 1/T, so the
    crossing is at ``1 / (2 (T + 2 tau))``; it is solved numerically here so
    the same code serves any plant built by ``plant_tf``.
    """
    period = loop.period_s

    def unit_open_loop(f):
        return plant_tf(f, loop) * integrator_tf(f, period, 1.0)

    # The integrator pole makes f = 0 singular; the sinc factors vanish at 1/T.
    grid = np.linspace(1e-6, 1.0 - 1e-6, 4001) / period
    phase = np.unwrap(np.angle(unit_open_loop(grid)))
    below = np.nonzero((phase[:-1] > -np.pi) & (phase[1:] <= -np.pi))[0]
    if below.size == 0:
        raise ValueError(f"no -180 deg crossing below {1 / period} Hz for delay_frames="
                         f"{loop.delay_frames}")
    i = below[0]

    def phase_excess(f):
        # Unwrap locally about the bracket's left end, where phase[i] is known.
        return np.angle(unit_open_loop(f) * np.exp(-1j * phase[i])) + phase[i] + np.pi

    return float(brentq(phase_excess, grid[i], grid[i + 1], xtol=1e-12 * period))


def max_integrator_gain_nyquist(loop: LoopModel) -> float:
    """Gain making ``|H_ol| = 1`` at the -180 deg crossing (mxlib's criterion).

    Closed form for this plant: ``2 sin(pi f_c T) / sinc(pi f_c T)^2``.
    """
    f_c = nyquist_crossover_hz(loop)
    return float(1.0 / np.abs(plant_tf(f_c, loop) * integrator_tf(f_c, loop.period_s, 1.0)))


def max_integrator_gain_discrete(loop: LoopModel) -> float:
    """Largest integrator gain with all sampled-loop poles inside the unit circle."""
    def excess(g):
        return pole_radius(loop, [g], [1.0]) - 1.0

    g_hi = 0.5
    while excess(g_hi) < 0:
        g_hi *= 2.0
        if g_hi > 1e3:
            raise ValueError("integrator appears stable for every gain: check the plant")
    return float(brentq(excess, 1e-9, g_hi, xtol=1e-12))


def max_integrator_gain(loop: LoopModel) -> float:
    """Stable-gain bound used by the optimiser: the stricter of both criteria.

    The frequency-domain cost uses the paper's continuous-form transfer
    functions, whose Nyquist limit differs slightly from the exact sampled
    loop's (0.806 vs 2(sqrt 2 - 1) = 0.828 for 1.5 frames); a gain must be
    stable in both models for its cost to mean anything.
    """
    return min(max_integrator_gain_nyquist(loop), max_integrator_gain_discrete(loop))
