"""Fault handling of the RTC: WFS watchdog, safe-state commands, divergence detection.

Pure and ROS-free: the RTC node feeds these classes wall-clock times [s] and modal
vectors [m rms] and acts on what they return (``docs/faults.md``).

- the WFS watchdog is :class:`eclips_common.watchdog.StreamWatchdog` (the DM
  watches its commands with it too).
- :class:`SafeCommand` is the command the RTC repeats every frame meanwhile: the
  last command held, or bled geometrically towards flat.
- :class:`DivergenceDetector` says when the residual, averaged over a short
  window, has grown past a threshold and well past what the WFS noise alone
  gives: the loop has become unstable at run time.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

RUNNING = "running"
SAFE_HOLD = "safe_hold"
SAFE_BLEED = "safe_bleed"
OPEN_LOOP = "open_loop"
#: Real time: every recent WFS frame was too old at arrival and skipped; the loop no longer commands.
SKIPPING = "skipping"
#: ``safe_state`` parameter value -> the RTC state it puts the loop in.
SAFE_STATES = {"hold": SAFE_HOLD, "bleed": SAFE_BLEED}

#: Frames whose residual the divergence detector averages: long enough that the
#: photon noise of one frame cannot open the loop (the mean square of 10 frames of
#: 10 modes scatters by 14 %), short enough that a loop growing by 5 % a frame is
#: caught a few frames after it crosses the threshold.
DIVERGENCE_WINDOW_FRAMES = 10
#: How far (in rms) the windowed residual must pass the rms the WFS noise alone gives a
#: stable loop before it counts as divergence. With the noise's echo through the loop
#: in the expectation, the mean square of pure noise over 10 frames of one mode passes
#: 3^2 its mean with a probability of ~5e-15 (chi-square, 10 degrees of freedom); a
#: loop growing 5 % a frame takes 23 frames to go from the noise to 3x it.
DIVERGENCE_NOISE_FACTOR = 3.0


class SafeCommand:
    """The modal command repeated every frame while the loop is in a safe state.

    ``hold`` repeats the last command (the DM keeps its shape, and a restarted WFS
    learns it from the surfaces the DM republishes); ``bleed`` multiplies it by
    ``bleed_factor_per_frame`` every frame, towards a flat DM.

    Parameters
    ----------
    safe_state : {"hold", "bleed"}
    bleed_factor_per_frame : float
        In (0, 1); used by ``bleed`` only.

    Raises
    ------
    ValueError
        For another safe state or a factor outside (0, 1).
    """

    def __init__(self, safe_state: str, bleed_factor_per_frame: float):
        if safe_state not in SAFE_STATES:
            raise ValueError(f"safe_state must be one of {', '.join(SAFE_STATES)}, got {safe_state!r}")
        if not 0.0 < bleed_factor_per_frame < 1.0:
            raise ValueError(f"bleed_factor_per_frame must be in (0, 1), got {bleed_factor_per_frame}")
        self.state = SAFE_STATES[safe_state]
        self._factor = bleed_factor_per_frame if safe_state == "bleed" else 1.0
        self._command_m = np.zeros(0)

    def start(self, last_command_m) -> None:
        """Enter the safe state from the last command the DM was sent (K,) [m rms]."""
        self._command_m = np.array(last_command_m, dtype=float)

    def next_m(self) -> np.ndarray:
        """The command (K,) [m rms] of the next frame in the safe state."""
        self._command_m = self._command_m * self._factor
        return self._command_m.copy()


class DivergenceDetector:
    """Says when the windowed rms of the residual passes a threshold.

    The rms of a frame is the root sum of squares of its modal residuals (the
    wavefront rms of the modes, which are orthonormal); the windowed rms is the
    root of the mean square over the last ``window_frames`` frames. The threshold
    is ``threshold_m``, or ``noise_factor`` times the rms the WFS noise alone puts
    in the measured residual of a stable loop (the root of the window's mean
    expected noise variance, given with each frame), whichever is larger: at a faint
    star the measurement noise passes any fixed threshold of a bright one, and an
    unstable loop still grows past both. Nothing is
    decided before the window is full, nor during the first ``grace_frames``
    frames after the loop closes (start or :meth:`reset`): while the loop settles
    from the open-loop residual, and while the first commands of a cold start
    arrive late, the residual is no sign of an unstable controller. A loop that
    is unstable still diverges after the grace and is opened then.

    Parameters
    ----------
    threshold_m : float
        Windowed rms [m] above which the loop is declared divergent, > 0.
    window_frames : int
        Frames averaged, >= 1.
    grace_frames : int
        Frames after closing the loop that are not judged, >= 0.
    noise_factor : float
        Multiple of the noise rms the residual must pass, >= 0 (0: ``threshold_m`` alone).

    Attributes
    ----------
    noise_rms_m : float
        The noise rms of the last full window [m] (0 before, or without noise given).
    threshold_used_m : float
        The threshold the last full window was judged against [m].

    Raises
    ------
    ValueError
        For a non-positive threshold, an empty window, a negative grace or noise factor.
    """

    def __init__(self, threshold_m: float, window_frames: int = DIVERGENCE_WINDOW_FRAMES,
                 grace_frames: int = 0, noise_factor: float = DIVERGENCE_NOISE_FACTOR):
        if not threshold_m > 0:
            raise ValueError(f"threshold_m must be > 0, got {threshold_m}")
        if window_frames < 1:
            raise ValueError(f"window_frames must be >= 1, got {window_frames}")
        if grace_frames < 0:
            raise ValueError(f"grace_frames must be >= 0, got {grace_frames}")
        if not noise_factor >= 0:
            raise ValueError(f"noise_factor must be >= 0, got {noise_factor}")
        self.threshold_m = threshold_m
        self.window_frames = window_frames
        self.grace_frames = grace_frames
        self.noise_factor = noise_factor
        self._squares_m2 = deque(maxlen=window_frames)
        self._noise_m2 = deque(maxlen=window_frames)
        self._frames_since_close = 0
        self.noise_rms_m = 0.0
        self.threshold_used_m = threshold_m

    def reset(self) -> None:
        """Forget the window and start a new grace (the loop closes again after a gap)."""
        self._squares_m2.clear()
        self._noise_m2.clear()
        self._frames_since_close = 0

    def update(self, residual_m, noise_var_m2=None) -> float | None:
        """Add one frame's residual (K,) [m rms] and the noise variance (K,) [m^2] expected in it.

        Returns
        -------
        float or None
            The windowed rms [m] when it passes the threshold, else None.
        """
        self._frames_since_close += 1
        if self._frames_since_close <= self.grace_frames:
            return None
        self._squares_m2.append(float(np.sum(np.square(residual_m))))
        self._noise_m2.append(0.0 if noise_var_m2 is None else float(np.sum(noise_var_m2)))
        if len(self._squares_m2) < self.window_frames:
            return None
        rms_m = math.sqrt(sum(self._squares_m2) / self.window_frames)
        self.noise_rms_m = math.sqrt(sum(self._noise_m2) / self.window_frames)
        self.threshold_used_m = max(self.threshold_m, self.noise_factor * self.noise_rms_m)
        return rms_m if rms_m > self.threshold_used_m else None
