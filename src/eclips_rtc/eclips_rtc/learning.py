"""Controllers learned from the RTC's own pseudo-open-loop telemetry (``telemetry.py``).

The paper optimises its controllers on the true disturbance PSDs; a real RTC has
only what its WFS measured. Three learners, each giving per-mode coefficients in
the RTC's recursion (``controllers.py``), so that the project's pole check, the
swap between frames and the analytic model (``transfer.py``) apply to them as to
the optimised integrators and ARMA(2,2):

- :func:`fit_pol_predictor`: a linear predictor on POL, ``C_k = sum_i h_i POL_{k-i}``,
  fitted by ridge least squares (weight cross-validated on the window) to minimise the
  frame residual it would leave over the telemetry window (the data-driven predictive
  control of CACAO);
- :func:`identify_vibration_model` and :func:`lqg_controller`: a damped oscillator
  per identified line plus a first-order continuum, identified by maximum
  likelihood (prediction error) from POL; steady-state Kalman filter and LQ
  regulator (``scipy.linalg.solve_discrete_are``) with the loop's delay in the
  regulator's state;
- :func:`reoptimise_integrator`: the disturbance and noise PSDs estimated from
  POL, the integrator gains re-optimised with ``optimize.optimize_integrator``.

A controller acting on POL, ``C = (N/D) POL`` with ``POL = M + P C``, is the
recursion on the measurement ``C (D - N P) = N M``: :func:`pol_controller_to_arma`.
Its nominal closed loop has the characteristic polynomial ``D`` (the
disturbance is fed forward), so what the pole check refuses is a controller whose
own recursion ``D - N P`` has a root outside the unit circle.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.linalg import LinAlgError, solve, solve_discrete_are
from scipy.ndimage import median_filter
from scipy.optimize import minimize
from scipy.signal import find_peaks, lfilter, ss2tf, welch

from .controllers import arma_to_pol_controller
from .optimize import ResidualModel, optimize_integrator
from .transfer import LoopModel, is_stable, wfs_tf

LEARNED_KINDS = ("learned_predictor", "lqg", "adaptive_integrator")
# Welch segments of about this many seconds (lines of a few Hz apart resolved at 100 Hz and 1 kHz).
_PSD_SEGMENT_S = 2.56
# Upper part of the band [fraction of Nyquist] whose PSD gives the white noise floor.
_NOISE_BAND = (0.75, 1.0)
# A line is a PSD peak this many times above the running median of the spectrum.
_LINE_PROMINENCE = 8.0
# Regulator's weights on the command [relative to the plant's], tried in turn: the first keeps the LQ
# problem regular (the delay makes the cost independent of the command computed this frame); the
# next ones lower the gains until the RTC's recursion has no pole outside the unit circle.
_COMMAND_WEIGHTS = (1e-6, 1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)
#: Candidate ridge weights of the cross-validated predictor (relative to the regressors' mean power).
RIDGE_GRID = np.logspace(-4, 2, 13)
# Telemetry rows below which a vibration model is not identified (a few periods of the slowest lines).
_MIN_IDENTIFY_FRAMES = 128


def _as_modes(pol_m) -> np.ndarray:
    pol = np.asarray(pol_m, dtype=float)
    if pol.ndim == 1:
        pol = pol[:, None]
    if pol.ndim != 2:
        raise ValueError(f"POL telemetry must be (frames, modes), got shape {pol.shape}")
    if not np.all(np.isfinite(pol)):
        raise ValueError("POL telemetry has non-finite values")
    return pol


def pol_controller_to_arma(num, den, plant) -> tuple[np.ndarray, np.ndarray]:
    """The RTC's ``(a, b)`` of controllers that act on POL, ``C = (N/D) POL``.

    Parameters
    ----------
    num, den : array_like, shape (K, n) and (K, d)
        Ascending powers of z^-1 per mode; ``den[:, 0] == 1``.
    plant : array_like
        The loop's discrete plant (``LoopModel.discrete_plant``), ``plant[0] == 0``.

    Returns
    -------
    a : ndarray (K, n)
        ``N``.
    b : ndarray (K, max(d, n + len(plant) - 1) - 1)
        ``-(D - N P)`` without its constant term 1.
    """
    num = np.atleast_2d(np.asarray(num, dtype=float))
    den = np.atleast_2d(np.asarray(den, dtype=float))
    plant = np.asarray(plant, dtype=float)
    if plant[0] != 0.0:
        raise ValueError("the plant must have no direct term (a delay of at least one sample)")
    if not np.allclose(den[:, 0], 1.0):
        raise ValueError("den must be monic (den[:, 0] == 1)")
    rows = [npoly.polysub(d, npoly.polymul(n, plant)) for n, d in zip(num, den)]
    width = max(len(r) for r in rows)
    b = np.zeros((num.shape[0], width - 1))
    for mode, r in enumerate(rows):
        b[mode, :len(r) - 1] = -r[1:]
    return num.copy(), b


def _ridge(x: np.ndarray, y: np.ndarray, weight: float) -> np.ndarray:
    normal = x.T @ x
    scale = np.trace(normal) / x.shape[1]
    return solve(normal + weight * scale * np.eye(x.shape[1]), x.T @ y, assume_a="pos")


def _cross_validated_taps(x: np.ndarray, y: np.ndarray, folds: int, plant: np.ndarray) -> np.ndarray:
    """Taps of the most regularised candidate within one standard error of the best held-out error.

    Candidates: every weight of :data:`RIDGE_GRID`, and no correction at all (taps 0),
    whose recursion is stable (the pole check refuses the others: with a small weight
    a predictor of a slow signal can extrapolate, a static gain over 1). The held-out
    target ``POL_k`` carries the WFS noise, which adds the same variance to every
    candidate's error, so the comparison is unbiased, but at a faint star that noise
    makes it as uncertain as the differences it measures: the one-standard-error rule
    (Hastie, Tibshirani & Friedman, *Elements of Statistical Learning*, 7.10) then
    keeps the loop open rather than feed it a predictor fitted to the noise.
    """
    edges = np.linspace(0, y.size, folds + 1).astype(int)
    errors = np.zeros((RIDGE_GRID.size + 1, folds))  # the last row: taps 0
    for f, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        train = np.ones(y.size, bool)
        train[lo:hi] = False
        for i, weight in enumerate(RIDGE_GRID):
            errors[i, f] = np.mean((y[lo:hi] - x[lo:hi] @ _ridge(x[train], y[train], weight)) ** 2)
        errors[-1, f] = np.mean(y[lo:hi] ** 2)
    candidates = [_ridge(x, y, weight) for weight in RIDGE_GRID] + [np.zeros(x.shape[1])]
    stable = np.array([_recursion_radius(h, [1.0], plant) <= 1.0 for h in candidates])
    mean = errors.mean(axis=1)
    best = int(np.argmin(np.where(stable, mean, np.inf)))
    within = stable & (mean <= mean[best] + errors[best].std(ddof=1) / np.sqrt(folds))
    return candidates[int(np.flatnonzero(within)[-1])]  # ordered from the weakest weight to taps 0


def _recursion_radius(num, den, plant: np.ndarray) -> float:
    """Largest pole modulus of the RTC recursion of one mode's POL controller ``C = (N/D) POL`` (1-D N, D)."""
    _, b = pol_controller_to_arma(np.atleast_2d(num), np.atleast_2d(den), plant)
    roots = np.roots(np.concatenate([[1.0], -b[0]]))
    return float(np.max(np.abs(roots))) if roots.size else 0.0


def fit_pol_predictor(pol_m, loop: LoopModel, order: int, regularisation: float | None = None,
                      folds: int = 5) -> np.ndarray:
    """Per-mode FIR predictor on POL minimising the frame residual over the telemetry.

    With ``C_k = sum_i h_i POL_{k-i}`` the frame residual is
    ``r_k = phi_k - sum_j p_j C_{k-j} = POL_k - n_k - sum_i h_i z_{k-i}``, ``z = p * POL``
    the POL through the plant; ``z`` holds no POL after ``k - 1``, so the WFS noise
    ``n_k`` is independent of it and the least squares on ``POL_k`` minimise the
    residual variance itself (noise propagation included).

    Parameters
    ----------
    pol_m : array_like, shape (N, K)
    loop : LoopModel
    order : int
        Taps per mode, >= 1.
    regularisation : float or None
        Ridge weight relative to the regressors' mean power, >= 0; None: chosen per
        mode among :data:`RIDGE_GRID` and no correction by ``folds``-fold cross-validation on
        contiguous blocks of the window (:func:`_cross_validated_taps`). A faint star's POL is mostly noise, and a weight right
        for a bright star then fits the noise (sample B at M_V 6, 100 Hz, 10 taps fitted
        on 10 s: 10.8 pm rms on the next 10 s with a weight of 1e-3, 9.9 pm cross-validated).
    folds : int
        Folds of the cross-validation, >= 2.

    Returns
    -------
    h : ndarray (K, order)

    Raises
    ------
    ValueError
        Too little telemetry for the order, bad order, regularisation or folds, non-finite POL.
    """
    pol = _as_modes(pol_m)
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    if regularisation is not None and (not np.isfinite(regularisation) or regularisation < 0):
        raise ValueError(f"regularisation must be None, or finite and >= 0, got {regularisation}")
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    plant = loop.discrete_plant()
    first = order + plant.size - 1
    if pol.shape[0] < first + 4 * order:
        raise ValueError(f"{pol.shape[0]} frames of telemetry for a predictor of order {order}: "
                         f"at least {first + 4 * order} needed")
    z = lfilter(plant, [1.0], pol, axis=0)
    rows = np.arange(first, pol.shape[0])
    h = np.zeros((pol.shape[1], order))
    for mode in range(pol.shape[1]):
        x = z[rows[:, None] - np.arange(order)[None, :], mode]
        y = pol[rows, mode]
        if not np.trace(x.T @ x) > 0:
            continue  # a mode with no signal is left open
        h[mode] = (_cross_validated_taps(x, y, folds, plant) if regularisation is None
                   else _ridge(x, y, regularisation))
    return h


@dataclass(frozen=True)
class VibrationModel:
    """One mode's POL as a first-order continuum, damped oscillators and white noise.

    ``x_{k+1} = rho x_k + w``, each line ``s_{k+1} = 2 r cos(2 pi f T) s_k - r^2 s_{k-1} + w_l``
    with ``r = exp(-2 pi zeta f T)``; ``POL_k = x_k + sum s_k + n_k``.

    Attributes
    ----------
    rate_hz : float
    continuum_pole : float
        ``rho`` in (0, 1).
    continuum_excitation_m2 : float
        Variance of ``w`` [m^2].
    lines_hz, damping, line_excitation_m2 : tuple of float
        Per line: frequency, damping ratio, excitation variance [m^2].
    noise_var_m2 : float
        Variance of the WFS noise ``n`` [m^2].
    """

    rate_hz: float
    continuum_pole: float
    continuum_excitation_m2: float
    lines_hz: tuple
    damping: tuple
    line_excitation_m2: tuple
    noise_var_m2: float

    def scaled(self, factor: float) -> "VibrationModel":
        """The same model for the telemetry multiplied by ``factor`` (every variance times its square)."""
        f2 = factor ** 2
        return VibrationModel(self.rate_hz, self.continuum_pole, self.continuum_excitation_m2 * f2, self.lines_hz,
                              self.damping, tuple(v * f2 for v in self.line_excitation_m2), self.noise_var_m2 * f2)

    def state_space(self):
        """``(A, H, Q, R)`` of the model: state transition, output row, process and noise covariances."""
        n = 1 + 2 * len(self.lines_hz)
        a = np.zeros((n, n))
        q = np.zeros((n, n))
        h = np.zeros((1, n))
        a[0, 0] = self.continuum_pole
        q[0, 0] = self.continuum_excitation_m2
        h[0, 0] = 1.0
        for i, (f_hz, zeta, var) in enumerate(zip(self.lines_hz, self.damping, self.line_excitation_m2)):
            j = 1 + 2 * i
            r = np.exp(-2 * np.pi * zeta * f_hz / self.rate_hz)
            a[j, j] = 2 * r * np.cos(2 * np.pi * f_hz / self.rate_hz)
            a[j, j + 1] = -r ** 2
            a[j + 1, j] = 1.0
            q[j, j] = var
            h[0, j] = 1.0
        return a, h, q, np.array([[self.noise_var_m2]])


def _kalman_gain(a, h, q, r) -> tuple[np.ndarray, float]:
    """Steady-state predictor covariance's gain ``K`` (x_{k|k} = x_{k|k-1} + K e_k) and innovation variance."""
    p = solve_discrete_are(a.T, h.T, q, r)
    s = float((h @ p @ h.T + r)[0, 0])
    return (p @ h.T) / s, s


def _innovations(model: VibrationModel, pol: np.ndarray) -> tuple[np.ndarray, float]:
    a, h, q, r = model.state_space()
    k, s = _kalman_gain(a, h, q, r)
    # x_{k+1|k} = A (I - K H) x_{k|k-1} + A K POL_k; e_k = POL_k - H x_{k|k-1}
    ident = np.eye(a.shape[0])
    num, den = ss2tf(a @ (ident - k @ h), a @ k, -h, np.ones((1, 1)))
    return lfilter(num[0], den, pol), s


def _neg_log_likelihood(model: VibrationModel, pol: np.ndarray, skip: int) -> float:
    try:
        e, s = _innovations(model, pol)
    except (LinAlgError, ValueError):
        return np.inf
    e = e[skip:]
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging trial model: an infinite cost
        cost = float(np.sum(e ** 2) / s + e.size * np.log(s))
    return cost if np.isfinite(cost) else np.inf


def noise_floor_psd(f_hz, psd) -> np.ndarray:
    """White-noise level of one-sided PSDs (F, K): their median over the top of the band."""
    f_hz = np.asarray(f_hz)
    band = (f_hz >= _NOISE_BAND[0] * f_hz[-1]) & (f_hz <= _NOISE_BAND[1] * f_hz[-1])
    return np.median(psd[band], axis=0)


def pol_psd(pol_m, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch one-sided PSDs of POL telemetry (N, K): ``f_hz`` (F,), ``psd`` (F, K) [m^2/Hz]."""
    pol = _as_modes(pol_m)
    nperseg = min(pol.shape[0], int(2 ** np.round(np.log2(_PSD_SEGMENT_S * rate_hz))))
    return welch(pol, fs=rate_hz, nperseg=nperseg, axis=0, detrend="constant")


def identify_vibration_model(pol_m, rate_hz: float, max_lines: int = 2) -> VibrationModel:
    """One mode's :class:`VibrationModel` from its POL telemetry (N,).

    Lines: the up-to-``max_lines`` strongest peaks of the Welch PSD standing
    ``_LINE_PROMINENCE`` times over its running median. Then every parameter
    (continuum pole and excitation, each line's frequency, damping and
    excitation, the noise) by maximum likelihood of the steady-state Kalman
    innovations (Nelder-Mead on their logarithms), from moment estimates.

    Raises
    ------
    ValueError
        For too short or non-finite telemetry.
    """
    pol = _as_modes(pol_m)
    if pol.shape[1] != 1:
        raise ValueError(f"identify_vibration_model takes one mode, got {pol.shape[1]}")
    pol = pol[:, 0] - pol[:, 0].mean()
    # Identified on the telemetry in units of its rms: Riccati solvers fail on covariances of
    # 1e-25 m^2 (every trial of a PC1 at 1 kHz did), and the simplex steps are relative anyway.
    scale = float(pol.std())
    if not scale > 0:
        raise ValueError("POL telemetry has no variance")
    pol = pol / scale
    if pol.size < _MIN_IDENTIFY_FRAMES:
        raise ValueError(f"{pol.size} frames of telemetry: at least {_MIN_IDENTIFY_FRAMES} needed to identify a model")
    variance = float(pol.var())
    f_hz, psd = pol_psd(pol, rate_hz)
    psd = psd[:, 0]
    noise_var = max(float(noise_floor_psd(f_hz, psd[:, None])[0]) * rate_hz / 2, 1e-6 * variance)
    continuum = median_filter(psd, size=9, mode="nearest")
    df = f_hz[1] - f_hz[0]
    peaks, _ = find_peaks(psd / np.maximum(continuum, 1e-300), height=_LINE_PROMINENCE)
    peaks = [p for p in peaks if 2 * df < f_hz[p] < 0.95 * f_hz[-1]]
    peaks = sorted(peaks, key=lambda p: (psd[p] - continuum[p]), reverse=True)[:max_lines]
    lines = [float(f_hz[p]) for p in sorted(peaks)]
    lag1 = float(np.dot(pol[1:], pol[:-1]) / np.dot(pol, pol))
    rho0 = float(np.clip(lag1, 0.5, 0.999))

    def unpack(x):
        n = len(lines)
        rho = 1.0 / (1.0 + np.exp(-x[0]))
        return VibrationModel(rate_hz, rho, float(np.exp(x[1])), tuple(float(np.exp(v)) for v in x[3:3 + n]),
                              tuple(float(np.exp(v)) for v in x[3 + n:3 + 2 * n]),
                              tuple(float(np.exp(v)) for v in x[3 + 2 * n:]), float(np.exp(x[2])))

    x0 = [np.log(rho0 / (1 - rho0)), np.log(max(variance * (1 - rho0 ** 2), 1e-30)), np.log(noise_var)]
    zeta0 = 0.02
    x0 += [np.log(f) for f in lines] + [np.log(zeta0)] * len(lines)
    for p in sorted(peaks):
        # The line's variance: its PSD over the continuum, within 3 bins; the oscillator's
        # excitation that gives it (stationary variance of an AR(2) process).
        near = slice(max(p - 3, 0), p + 4)
        line_var = max(float(np.sum(psd[near] - continuum[near]) * df), 1e-6 * variance)
        r = np.exp(-2 * np.pi * zeta0 * f_hz[p] / rate_hz)
        a1, a2 = 2 * r * np.cos(2 * np.pi * f_hz[p] / rate_hz), -r ** 2
        x0.append(np.log(line_var * (1 + a2) * ((1 - a2) ** 2 - a1 ** 2) / (1 - a2)))
    skip = min(pol.size // 10, 100)
    # Simplex steps: a factor of ~1.6 on the variances, damping and pole odds, but a quarter of
    # a PSD bin on each line frequency (a larger step leaves a narrow line's likelihood peak).
    steps = [0.5, 0.5, 0.5] + [0.25 * df / f for f in lines] + [0.5] * (2 * len(lines))
    simplex = np.vstack([x0, np.array(x0) + np.diag(steps)])
    result = minimize(lambda x: _neg_log_likelihood(unpack(x), pol, skip), np.array(x0), method="Nelder-Mead",
                      options={"maxiter": 300 * len(x0), "xatol": 1e-5, "fatol": 1e-6 * pol.size,
                               "initial_simplex": simplex})
    model = unpack(result.x)
    if not np.isfinite(_neg_log_likelihood(model, pol, skip)):
        raise ValueError("no vibration model fits this telemetry (the likelihood is not finite)")
    return model.scaled(scale)


def lqg_controller(model: VibrationModel, loop: LoopModel) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state LQG controller from POL for one mode: ``(num, den)`` of ``C = (N/D) POL``, ascending z^-1.

    The regulator's state is the disturbance model's plus the commands still to
    land (``len(plant) - 2`` of them): the frame residual
    ``r_{k+1} = H x_{k+1} - sum_j p_j C_{k+1-j}`` is a linear function of it and of
    ``C_k``. The LQ cost is the residual's mean square over the exposure, the DM
    holding ``C_{k+1-j}`` for the fraction ``p_j`` of it:
    ``sum_j p_j (phi - C_{k+1-j})^2 = r_{k+1}^2 + sum_j p_j (C_{k+1-j} - sum_i p_i C_{k+1-i})^2``.
    The second term, the DM's step within an exposure, is what the frame residual
    does not see: with 1.5 frames of delay (``p = [0, 1/2, 1/2]``) it is
    ``(C_k - C_{k-1})^2 / 4``, and without it the regulator is free to put an
    oscillation at the Nyquist frequency into the commands (sample B, 100 Hz, M_V 4:
    commands +-50 pm for a 5 pm correction), which the frame residual cancels but
    the coronagraph would see, and which a swap to another controller leaves on the
    DM. Plus a weight on ``C_k``: the smallest
    of ``_COMMAND_WEIGHTS`` whose controller's recursion on the measurement
    (:func:`pol_controller_to_arma`) has no pole outside the unit circle, which the
    pole check refuses (a static gain over 1 from POL to the command has one). The
    estimator is the Kalman filter of the model on POL.
    """
    if not np.isclose(model.rate_hz, loop.rate_hz):
        raise ValueError(f"model identified at {model.rate_hz} Hz, loop at {loop.rate_hz} Hz")
    # The gains do not depend on the scale of the model; the Riccati solvers do (see above).
    a, h, q, r = model.scaled(1.0 / np.sqrt(model.noise_var_m2 + model.continuum_excitation_m2)).state_space()
    n = a.shape[0]
    plant = loop.discrete_plant()
    m = plant.size - 1  # the oldest command still landing is C_{k+1-m}: m - 1 past commands in the state
    hist = m - 1
    big_a = np.zeros((n + hist, n + hist))
    big_a[:n, :n] = a
    for i in range(1, hist):
        big_a[n + i, n + i - 1] = 1.0
    big_b = np.zeros((n + hist, 1))
    if hist:
        big_b[n, 0] = 1.0
    cost_row = np.concatenate([h @ a, -plant[2:][None, :]], axis=1) if hist else h @ a
    d = -plant[1]
    # The step term on [C_k, C_{k-1} .. C_{k-hist}]: their p-weighted variance.
    fractions = plant[1:]
    step = np.diag(fractions) - np.outer(fractions, fractions)
    q_lq = cost_row.T @ cost_row
    q_lq[n:, n:] += step[1:, 1:]
    s_lq = cost_row.T * d
    s_lq[n:, 0] += step[1:, 0]
    r_lq = d ** 2 + step[0, 0]
    k_f, _ = _kalman_gain(a, h, q, r)
    for weight in _COMMAND_WEIGHTS:
        num, den = _lqg_for_weight(a, h, k_f, big_a, big_b, (q_lq, s_lq, r_lq + weight * float(plant @ plant)), hist)
        if _recursion_radius(num, den, plant) <= 1.0:
            break
    return num, den


def _lqg_for_weight(a, h, k_f, big_a, big_b, cost, hist):
    """``(num, den)`` of the LQG controller (:func:`lqg_controller`) for one LQ ``cost``: its state, cross
    and command weights ``(Q, S, R)``, ``R`` including the weight on the command."""
    n = a.shape[0]
    q_lq, s_lq, r_lq = cost
    r_lq = np.array([[r_lq]])
    p_lq = solve_discrete_are(big_a, big_b, q_lq, r_lq, s=s_lq)
    gain = solve(r_lq + big_b.T @ p_lq @ big_b, big_b.T @ p_lq @ big_a + s_lq.T)
    k_x, k_h = gain[:, :n], gain[:, n:]
    filt = np.eye(n) - k_f @ h
    # State [x_{k|k-1}; C_{k-1} .. C_{k-hist}], input POL_k, output C_k = -K [x_{k|k}; history].
    c_out = np.concatenate([-k_x @ filt, -k_h], axis=1)
    d_out = -k_x @ k_f
    ac = np.zeros((n + hist, n + hist))
    bc = np.zeros((n + hist, 1))
    ac[:n, :n] = a @ filt
    bc[:n] = a @ k_f
    if hist:
        ac[n] = c_out[0]
        bc[n] = d_out[0]
        for i in range(1, hist):
            ac[n + i, n + i - 1] = 1.0
    num, den = ss2tf(ac, bc, c_out, d_out)
    return num[0], den


def reoptimise_integrator(pol_m, loop: LoopModel) -> np.ndarray:
    """Integrator gains (K,) re-optimised on the disturbance and noise PSDs estimated from POL.

    The POL PSD is the boxcar-averaged disturbance's plus the white WFS noise's:
    the noise level is the PSD's floor at the top of the band, the disturbance PSD
    what is left divided by ``|H_WFS|^2``, with nothing above Nyquist. The
    optimiser is the one the analytic model uses (``optimize_integrator``).
    """
    f_hz, psd = pol_psd(pol_m, loop.rate_hz)
    noise_psd = noise_floor_psd(f_hz, psd)
    disturbance = np.clip(psd - noise_psd[None, :], 0.0, None) / np.abs(wfs_tf(f_hz, loop.period_s))[:, None] ** 2
    model = ResidualModel(f_hz, disturbance.T, loop, above_nyquist="zero")
    return optimize_integrator(model, noise_psd).gains


@dataclass(frozen=True)
class LearningConfig:
    """What a learner fits and from how much telemetry.

    Attributes
    ----------
    kind : one of :data:`LEARNED_KINDS`
    window_frames : int
        Telemetry rows a fit uses (the most recent).
    predictor_order : int
        Taps of the POL predictor per mode.
    predictor_regularisation : float or None
        Its ridge weight (relative); None: cross-validated (``fit_pol_predictor``).
    max_lines : int
        Lines per mode in the LQG's model.
    delay_margin_frames : float
        A fit must also keep every mode's closed loop stable with the delay off by up
        to this many frames (checked at +-margin and +-margin/2; 0 = the nominal delay
        only). Learned predictors are tuned to the delay: sample B at 100 Hz and M_V 0, the
        learned predictor's loop is unstable at 1 and at 2 frames (docs/closed_loop.md).
    stable_delay_search_frames : float
        How far past the nominal delay a fit's stable delay (``ArmaBank.stable_delay_frames``)
        is searched, where it is fitted (a real-time RTC skips frames older than it); 0 = not searched.
    """

    kind: str
    window_frames: int
    predictor_order: int = 10
    predictor_regularisation: float | None = None
    max_lines: int = 2
    delay_margin_frames: float = 0.0
    stable_delay_search_frames: float = 0.0

    def __post_init__(self):
        if self.kind not in LEARNED_KINDS:
            raise ValueError(f"learned controller kind must be one of {LEARNED_KINDS}, got {self.kind!r}")
        if not self.delay_margin_frames >= 0:
            raise ValueError(f"delay_margin_frames must be >= 0, got {self.delay_margin_frames}")
        if not self.stable_delay_search_frames >= 0:
            raise ValueError(f"stable_delay_search_frames must be >= 0, got {self.stable_delay_search_frames}")

    def check_delay_margin(self, a, b, loop: LoopModel) -> None:
        """Raise ValueError, naming the mode and the delay, when a mode's loop is unstable within the margin."""
        margin = self.delay_margin_frames
        for delay in (loop.delay_frames + s * margin for s in (-1.0, -0.5, 0.5, 1.0) if margin):
            if delay < 0:
                continue
            perturbed = LoopModel(loop.rate_hz, delay)
            for mode in range(a.shape[0]):
                if np.any(a[mode] != 0) and not is_stable(perturbed, a[mode], b[mode]):
                    raise ValueError(f"mode {mode}: the closed loop is unstable with {delay:g} frames of delay "
                                     f"(delay_margin_frames {margin:g} around {loop.delay_frames:g})")


def _vibration_model(pol_m: np.ndarray, rate_hz: float, max_lines: int, mode: int) -> VibrationModel:
    """A mode's model; one without lines when the lines' fit fails (the error names the mode if both do)."""
    try:
        return identify_vibration_model(pol_m, rate_hz, max_lines)
    except (ValueError, LinAlgError) as exc:
        if max_lines == 0:
            raise ValueError(f"mode {mode}: {exc}") from exc
    try:
        return identify_vibration_model(pol_m, rate_hz, 0)
    except (ValueError, LinAlgError) as exc:
        raise ValueError(f"mode {mode}: {exc}") from exc


# Fraction of the telemetry window an LQG's model is checked on, after being identified on the rest.
_HELD_OUT_FRACTION = 0.2


# Standard errors by which an LQG must beat its mode's fixed controller on the held-out telemetry.
# Over 5 blocks (4 degrees of freedom) a candidate no better than the reference passes one
# standard error 19 % of the time, two 6 %: with 10 modes and a fit every 2 s, one standard error
# let noise-driven LQGs in at faint stars (sample B, 100 Hz, M_V 10: 1.01x the integrator's residual).
_HELD_OUT_STANDARD_ERRORS = 2.0


def _clearly_better(pol_m: np.ndarray, candidate, reference, plant: np.ndarray, first: int,
                    blocks: int = 5) -> bool:
    """Whether the POL controller ``candidate`` ``(N, D)`` leaves a lower frame residual than ``reference``
    (``(N, D)``) on the telemetry (N,) from row ``first`` on, by more than
    ``_HELD_OUT_STANDARD_ERRORS`` standard errors (over ``blocks`` contiguous blocks).

    The residual a controller would have left is ``POL_k - (p * C)_k``. Both share the
    WFS noise of ``POL_k`` (the commands come a frame or more later, so the
    difference is unbiased); at a faint star that noise hides an identified model's
    error, whose correction then only feeds the noise into the loop (sample B, 100 Hz,
    M_V 10: a mode's residual 8x its open loop's), so the difference must stand out of
    its own scatter, on rows the model was not fitted on.
    """
    def squared_residual(pair):
        return (pol_m - lfilter(plant, [1.0], lfilter(pair[0], pair[1], pol_m))) ** 2

    gain = squared_residual(candidate) - squared_residual(reference)
    means = np.array([chunk.mean() for chunk in np.array_split(gain[first:], blocks)])
    return bool(means.mean() < -_HELD_OUT_STANDARD_ERRORS * means.std(ddof=1) / np.sqrt(blocks))


def learn_controller(config: LearningConfig, pol_m, loop: LoopModel,
                     fixed: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-mode ``(a, b)`` of the RTC's recursion, learned from POL telemetry (N, K).

    Parameters
    ----------
    fixed : (a, b), optional
        The fixed recursion the loop started with (``ArmaBank.a``, ``ArmaBank.b``, K modes).
        An LQG mode gets its LQG only where that is clearly better than its fixed
        controller on the held-out telemetry, and its fixed controller otherwise; None:
        the reference is no correction. Each fit decides anew against the fixed
        controllers, never against an earlier fit (whose errors would become the bar).

    Raises
    ------
    ValueError
        When the telemetry does not allow the fit (too short, non-finite, no model fits),
        or ``fixed`` is not for K modes.
    """
    pol = _as_modes(pol_m)
    plant = loop.discrete_plant()
    if config.kind == "learned_predictor":
        h = fit_pol_predictor(pol, loop, config.predictor_order, config.predictor_regularisation)
        return pol_controller_to_arma(h, np.ones((h.shape[0], 1)), plant)
    if config.kind == "adaptive_integrator":
        gains = reoptimise_integrator(pol, loop)
        # A gain of 0 leaves its mode open (no recursion), as ControllerSet.bank does.
        return gains[:, None], (gains > 0).astype(float)[:, None]
    if fixed is None:  # no correction: a = 0, no recursion
        fixed = (np.zeros((pol.shape[1], 1)), np.zeros((pol.shape[1], 0)))
    a_fixed, b_fixed = (np.atleast_2d(np.asarray(c, dtype=float)) for c in fixed)
    if a_fixed.shape[0] != pol.shape[1] or b_fixed.shape[0] != pol.shape[1]:
        raise ValueError(f"the fixed controllers are for {a_fixed.shape[0]} modes, the telemetry has "
                         f"{pol.shape[1]}")
    fallback = list(zip(a_fixed, b_fixed))
    references = [arma_to_pol_controller(a_m, b_m, plant) for a_m, b_m in fallback]
    # Each mode's model is identified on the window but its last _HELD_OUT_FRACTION; its LQG is used only if
    # clearly better there than the mode's fixed controller (or no correction). At a faint star, where an
    # identified model is mostly noise, the optimised integrator the loop started with stays.
    held_out = int(round(pol.shape[0] * (1.0 - _HELD_OUT_FRACTION)))
    rows = []
    for mode, reference in enumerate(references):
        model = _vibration_model(pol[:held_out, mode], loop.rate_hz, config.max_lines, mode)
        num, den = lqg_controller(model, loop)
        if _clearly_better(pol[:, mode], (num, den), reference, plant, held_out):
            a_m, b_m = pol_controller_to_arma(num, den, plant)
            rows.append((a_m[0], b_m[0]))
        else:
            rows.append(fallback[mode])
    a = np.zeros((len(rows), max(len(a_m) for a_m, _ in rows)))
    b = np.zeros((len(rows), max(len(b_m) for _, b_m in rows)))
    for mode, (a_m, b_m) in enumerate(rows):
        a[mode, :len(a_m)] = a_m
        b[mode, :len(b_m)] = b_m
    return a, b
