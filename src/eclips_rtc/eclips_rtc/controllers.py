"""Time-domain modal controllers for the RTC, vectorised over modes.

Same sign convention as ``transfer.py``::

    C_k = sum_{n=1..p} b_n C_{k-n} + sum_{m=0..q} a_m M_{k-m}

``M_k`` is the modal measurement of the residual, ``C_k`` the modal command
the DM applies with a minus sign (the correction subtracts it). The integrator
is ``a = [g]``, ``b = [1]``; a leaky integrator has ``b = [1 - leak]``.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.optimize import brentq
from scipy.signal import lfilter

from eclips_rtc.transfer import LoopModel, closed_loop_poles, measurement_noise_gain, pole_radius

# Controller poles may sit on the unit circle (the integrator's z = 1) but not
# outside it; the tolerance absorbs np.roots round-off for b1 = 1.
_POLE_TOLERANCE = 1e-9
# sum(a) below this fraction of max |a_m| is a controller with no static gain
# (e.g. a pure differentiator): restart_from cannot find its steady measurement.
_STEADY_STATE_TOLERANCE = 1e-9


def arma_to_pol_controller(a, b, plant: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One mode's RTC recursion ``(a, b)`` as a controller on POL, ``C = (N/D) POL``: ``N = A``, ``D = B + A P``.

    From ``C B = A M`` and ``M = POL - P C`` (``plant`` P, ``LoopModel.discrete_plant``);
    the inverse is ``learning.pol_controller_to_arma``.
    """
    a = np.asarray(a, dtype=float)
    return a, npoly.polyadd(np.concatenate([[1.0], -np.asarray(b, dtype=float)]), npoly.polymul(a, plant))


def stable_delay_frames(loop: LoopModel, a, b, search_frames: float, step_frames: float = 0.1) -> float:
    """Delay up to which one mode's closed loop stays stable, from ``loop.delay_frames`` on.

    A frame the RTC answers late lands its command later than the controller was
    designed for; delayed so for long enough (a backlog after a stall), a loop
    past this delay diverges. The delays ``loop.delay_frames + j step_frames``
    up to ``search_frames`` more are checked (``transfer.pole_radius`` of the
    sampled loop at each); between the last stable one and the first unstable
    one the boundary (pole modulus 1) is solved to 1e-6 frame.

    Returns
    -------
    float
        The delay [frames] at which a closed-loop pole reaches the unit circle;
        ``inf`` when the loop is stable at every delay checked (an uncontrolled
        mode, ``a = 0``, always is). An unstable window narrower than
        ``step_frames`` can be missed.

    Raises
    ------
    ValueError
        If the loop is unstable at its own delay, or the search span or step is not > 0.
    """
    if not (search_frames > 0 and step_frames > 0):
        raise ValueError(f"search_frames and step_frames must be > 0, got {search_frames}, {step_frames}")
    a, b = np.atleast_1d(np.asarray(a, dtype=float)), np.atleast_1d(np.asarray(b, dtype=float))
    if not np.any(a):
        return np.inf

    def excess(delay_frames: float) -> float:
        return pole_radius(LoopModel(loop.rate_hz, delay_frames), a, b) - 1.0

    if excess(loop.delay_frames) >= 0:
        raise ValueError(f"controller a = {a.tolist()}, b = {b.tolist()}: the closed loop is unstable at its "
                         f"own delay ({loop.delay_frames:g} frames)")
    delays = loop.delay_frames + step_frames * np.arange(1, int(np.floor(search_frames / step_frames)) + 1)
    stable_frames = loop.delay_frames
    for delay_frames in delays:
        if excess(delay_frames) >= 0:
            return float(brentq(excess, stable_frames, delay_frames, xtol=1e-6))
        stable_frames = delay_frames
    return np.inf


class ArmaBank:
    """Independent ARMA/IIR controllers for K modes.

    Parameters
    ----------
    a : array_like, shape (K, q+1)
        Measurement coefficients ``a_0..a_q`` per mode.
    b : array_like, shape (K, p)
        Recursive coefficients ``b_1..b_p`` per mode (p may be 0).
    loop : LoopModel, optional
        When given, every mode's closed loop must also be stable (all poles of
        the sampled loop inside the unit circle) or construction fails; its
        largest pole modulus and measurement noise gain are then computed here,
        once (where the bank is built: a learner's worker, not the frame callback).

    Attributes
    ----------
    loop : LoopModel or None
        The loop the bank was checked for.
    noise_gains : ndarray (K,) or None
        Each mode's ``transfer.measurement_noise_gain`` in ``loop`` (None without a loop).

    Raises
    ------
    ValueError
        For non-finite coefficients, bad shapes, a controller pole outside
        the unit circle or an unstable closed loop, naming the mode.
    """

    def __init__(self, a, b, loop: LoopModel | None = None):
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        if a.ndim != 2 or a.shape[1] < 1:
            raise ValueError(f"a must be (K, q+1) with q >= 0, got shape {a.shape}")
        if b.ndim != 2 or b.shape[0] != a.shape[0]:
            raise ValueError(f"b must be (K, p) with K = {a.shape[0]}, got shape {b.shape}")
        for name, arr in (("a", a), ("b", b)):
            bad = np.argwhere(~np.isfinite(arr))
            if bad.size:
                mode, coef = bad[0]
                offset = 0 if name == "a" else 1
                raise ValueError(f"mode {mode}: coefficient {name}{coef + offset} is "
                                 f"{arr[mode, coef]} (must be finite)")
        radii = np.zeros(a.shape[0])
        for mode in range(a.shape[0]):
            if b.shape[1]:
                radius = np.max(np.abs(np.roots(np.concatenate([[1.0], -b[mode]]))))
                if radius > 1.0 + _POLE_TOLERANCE:
                    raise ValueError(f"mode {mode}: coefficients b = {b[mode].tolist()} put a "
                                     f"controller pole outside the unit circle (|z| = {radius:.6g})")
            if loop is not None:
                poles = closed_loop_poles(loop, a[mode], b[mode])
                # An uncontrolled mode (a = 0, b = 0) has no closed-loop dynamics.
                radius = np.max(np.abs(poles)) if poles.size else 0.0
                if radius >= 1.0:
                    raise ValueError(f"mode {mode}: coefficients a = {a[mode].tolist()}, "
                                     f"b = {b[mode].tolist()} make the closed loop unstable at "
                                     f"{loop.rate_hz} Hz, {loop.delay_frames} frames delay "
                                     f"(pole |z| = {radius:.6g})")
                radii[mode] = radius
        self.a = a
        self.b = b
        self.loop = loop
        self._pole_radii = radii if loop is not None else None
        self.noise_gains = None if loop is None else self._noise_gains_from_scratch(loop)
        self._stable_delays_frames: dict[float, float] = {}
        self._measurements = np.zeros_like(a)
        self._commands = np.zeros_like(b)

    @property
    def num_modes(self) -> int:
        return self.a.shape[0]

    def reset(self) -> None:
        """Forget the measurement and command history."""
        self._measurements[:] = 0.0
        self._commands[:] = 0.0

    def restart_from(self, command_m) -> None:
        """Restart the recursion in the steady state whose command is ``command_m`` (K,).

        For resuming control of a DM that has been holding ``command_m``: every
        past command is set to it and every past measurement to the constant
        ``M*`` that keeps the recursion there, ``C = sum(b) C + sum(a) M*``. With
        integral action (``sum(b) = 1``, the integrator) ``M* = 0``, so the next
        command is ``command_m + a_0 M_k``; otherwise the next command equals
        ``command_m`` when the next measurement equals ``M*`` (bumpless). A mode
        with ``sum(a) = 0`` and no integral action has no such steady state
        unless ``command_m`` is 0; its past measurements are set to 0.
        """
        c = np.asarray(command_m, dtype=float)
        if c.shape != (self.num_modes,):
            raise ValueError(f"command must have shape ({self.num_modes},), got {c.shape}")
        sum_a = self.a.sum(axis=1)
        has_steady_state = np.abs(sum_a) > _STEADY_STATE_TOLERANCE * np.max(np.abs(self.a), axis=1)
        steady_m = np.divide(c * (1.0 - self.b.sum(axis=1)), sum_a,
                             out=np.zeros_like(c), where=has_steady_state)
        self._measurements[:] = steady_m[:, None]
        self._commands[:] = c[:, None]

    def load_history(self, measurements_m, commands_m) -> None:
        """Continue the recursion from a loop's past: ``measurements_m``, ``commands_m`` (N, K), oldest first.

        For a controller swapped in while the loop runs: its next command is the one
        it would give had it been running all along on the same measurements and
        commands (missing history, N shorter than the recursion, counts as 0).
        """
        m = np.asarray(measurements_m, dtype=float)
        c = np.asarray(commands_m, dtype=float)
        for name, arr in (("measurements_m", m), ("commands_m", c)):
            if arr.ndim != 2 or arr.shape[1] != self.num_modes:
                raise ValueError(f"{name} must be (N, {self.num_modes}), got shape {arr.shape}")
        self.reset()
        n_m = min(m.shape[0], self._measurements.shape[1])
        n_c = min(c.shape[0], self._commands.shape[1])
        self._measurements[:, :n_m] = m[::-1][:n_m].T
        self._commands[:, :n_c] = c[::-1][:n_c].T

    def _noise_gains_from_scratch(self, loop: LoopModel) -> np.ndarray:
        return np.array([measurement_noise_gain(loop, self.a[m], self.b[m]) for m in range(self.num_modes)])

    def noise_gains_in(self, loop: LoopModel) -> np.ndarray:
        """Each mode's ``transfer.measurement_noise_gain`` (K,) in ``loop``: those of the check when
        the bank was checked for it, else computed.

        Raises
        ------
        ValueError
            For a mode whose closed loop in ``loop`` is not stable.
        """
        return self.noise_gains if loop == self.loop else self._noise_gains_from_scratch(loop)

    def stable_delay_frames(self, search_frames: float) -> float:
        """Delay [frames] past which the first mode's closed loop goes unstable, in the loop the bank was
        checked for (:func:`stable_delay_frames`, searched up to ``search_frames`` past its delay).

        ``inf`` when every mode is stable over the whole search. Kept per ``search_frames``: the bank
        a learner's worker makes is asked there, and the frame callback that swaps it in gets the value.

        Raises
        ------
        ValueError
            If the bank was built without a loop.
        """
        if self.loop is None:
            raise ValueError("the bank was built without a loop: no delay to start from")
        key = float(search_frames)
        if key not in self._stable_delays_frames:
            self._stable_delays_frames[key] = min(
                stable_delay_frames(self.loop, self.a[m], self.b[m], key) for m in range(self.num_modes))
        return self._stable_delays_frames[key]

    def settling_frames(self, loop: LoopModel, tolerance: float = 1e-3) -> int:
        """Frames after which the slowest mode's closed-loop free response is below ``tolerance`` of its start.

        The span of POL :meth:`load_pol_history` needs: its start from rest is forgotten
        by then. At least the recursion's and the plant's lengths; every frame (the whole
        window) for a controlled mode whose closed loop is on the edge of stability (pole
        modulus >= 1 - 1e-9).
        """
        shortest = max(self.a.shape[1], self.b.shape[1], loop.discrete_plant().size)
        # An uncontrolled mode (a = 0) commands 0 from rest whatever its poles; the poles of the
        # loop the bank was checked for are known (a swap asks for them in the frame's callback).
        radii = (self._pole_radii if loop == self.loop else
                 [pole_radius(loop, self.a[m], self.b[m]) for m in range(self.num_modes)])
        radius = max((radii[m] for m in range(self.num_modes) if np.any(self.a[m])), default=0.0)
        if radius <= 0.0:
            return shortest
        if radius >= 1.0 - 1e-9:
            return np.iinfo(np.int64).max
        return shortest + int(np.ceil(np.log(tolerance) / np.log(radius)))

    def load_pol_history(self, pol_m, plant: np.ndarray) -> None:
        """Continue the recursion from the past it would have made in the loop on ``pol_m`` (N, K), oldest first.

        For a controller swapped in while the loop runs: its commands over the window
        are ``C = (N/D) POL`` (:func:`arma_to_pol_controller`, from rest at the first
        row), its measurements ``M = POL - P C`` (``plant`` P), and its next command is
        the one it would give had it run the loop all along. Loading the measured past
        instead (:meth:`load_history`) starts a recursion with poles of its own from a
        state it would not have reached, and its free response from there is a
        transient (``benchmarks/swap_transient.py``). The DM still holds the outgoing
        controller's command: the measurements after the swap carry the difference.
        """
        pol = np.asarray(pol_m, dtype=float)
        if pol.ndim != 2 or pol.shape[1] != self.num_modes:
            raise ValueError(f"pol_m must be (N, {self.num_modes}), got shape {pol.shape}")
        if not np.all(np.isfinite(pol)):
            raise ValueError("pol_m has non-finite values")
        commands = np.zeros_like(pol)
        for mode in range(self.num_modes):
            commands[:, mode] = lfilter(*arma_to_pol_controller(self.a[mode], self.b[mode], plant), pol[:, mode])
        self.load_history(pol - lfilter(plant, [1.0], commands, axis=0), commands)

    def update(self, measurement) -> np.ndarray:
        """Take ``M_k`` (K,) and return ``C_k`` (K,)."""
        m = np.asarray(measurement, dtype=float)
        if m.shape != (self.num_modes,):
            raise ValueError(f"measurement must have shape ({self.num_modes},), got {m.shape}")
        # One sum settles the usual case: a NaN or an infinity anywhere makes it non-finite.
        if not math.isfinite(float(np.add.reduce(m))) and not np.all(np.isfinite(m)):
            raise ValueError(f"measurement has non-finite values at modes "
                             f"{np.nonzero(~np.isfinite(m))[0].tolist()}")
        # The histories shift in place: np.roll builds a new array each call, and its two
        # calls were two thirds of an update. numpy copies overlapping slices correctly.
        self._measurements[:, 1:] = self._measurements[:, :-1]
        self._measurements[:, 0] = m
        command = (np.einsum("km,km->k", self.a, self._measurements)
                   + np.einsum("kn,kn->k", self.b, self._commands))
        if self.b.shape[1]:
            self._commands[:, 1:] = self._commands[:, :-1]
            self._commands[:, 0] = command
        return command


class IntegratorBank(ArmaBank):
    """Per-mode (leaky) integrators ``C_k = (1 - leak) C_{k-1} + g M_k``.

    Parameters
    ----------
    gains : array_like, shape (K,)
        Loop gains, >= 0.
    leak : float or array_like, shape (K,)
        Leak in [0, 1): 0 is the pure integrator.
    loop : LoopModel, optional
        Reject gains that make the sampled closed loop unstable.
    """

    def __init__(self, gains, leak=0.0, loop: LoopModel | None = None):
        g = np.asarray(gains, dtype=float)
        if g.ndim != 1:
            raise ValueError(f"gains must be 1-D (K,), got shape {g.shape}")
        bad = np.nonzero(~np.isfinite(g) | (g < 0))[0]
        if bad.size:
            raise ValueError(f"mode {bad[0]}: gain {g[bad[0]]} must be finite and >= 0")
        leak = np.broadcast_to(np.asarray(leak, dtype=float), g.shape)
        bad = np.nonzero(~np.isfinite(leak) | (leak < 0) | (leak >= 1))[0]
        if bad.size:
            raise ValueError(f"mode {bad[0]}: leak {leak[bad[0]]} must be in [0, 1)")
        super().__init__(g[:, None], (1.0 - leak)[:, None], loop=loop)

    @property
    def gains(self) -> np.ndarray:
        return self.a[:, 0]
