"""Automatic tracking of each coil's carrier phase and frequency from lock-in outputs.

The paper tuned the 16 Hz reference to 15.95 Hz by hand until the phase stopped drifting.
Here the drift is measured instead: a reference at f_ref demodulating a carrier at
f_true = f_ref + df leaves Z_i rotating as exp(i 2 pi df t). All three components of coil
i share that carrier, and a sign change of a component is a 180 degree jump, so the
tracker measures the *sign-invariant* carrier phase

    m_i = arg(sum_c Z_ic^2) / 2        (defined modulo pi, weighted by amplitude^2)

and follows it with a second-order (phase + frequency) polynomial filter: an expanding-
memory least-squares line fit that turns into a fading-memory filter of memory
``memory_s`` (Brookner's g-h filter: g = 1 - theta^2, h = (1 - theta)^2). Residuals are
wrapped to (-pi/2, pi/2], so sign flips of components never move the track, and the
type-2 loop follows a constant frequency offset with no steady-state lag. Updates are
gated on amplitude (SNR); below the gate the track coasts on its frequency.

Referencing (for the sign logic): the tracked phase psi_i(t) is the carrier phase of the
lock-in output of coil i, common to its three components and continuous (never wrapped).
Z_i exp(-i psi_i) is real up to noise; its sign per component is the field's sign up to
one overall sign per coil (the modulo-pi ambiguity of psi_i), fixed at the handshake.
The tracked frequency is f_ref + dpsi/dt / (2 pi).
"""

from __future__ import annotations

import math

import numpy as np


class CarrierTracker:
    """Streaming per-coil carrier phase / frequency-offset tracker.

    Parameters
    ----------
    ncoils : number of coils.
    memory_s : fading memory [s] once enough updates are in.
    update_dt_s : nominal update interval [s] (the decimated lock-in rate).
    min_amplitude : gate [T] on sqrt(sum_c |Z_ic|^2); below it the track coasts.
    """

    def __init__(self, ncoils: int, memory_s: float, update_dt_s: float,
                 min_amplitude: float) -> None:
        self.ncoils = ncoils
        theta = max(0.0, 1.0 - update_dt_s / memory_s)
        self.g_fade = 1.0 - theta**2
        self.h_fade = (1.0 - theta) ** 2
        self.min_amplitude = float(min_amplitude)
        self.psi = [0.0] * ncoils  # rad, at t_last
        self.dw = [0.0] * ncoils  # rad/s, frequency offset from the reference
        self.t_last = [math.nan] * ncoils  # s
        self.n = [-1] * ncoils  # updates so far (-1: not initialised)

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Predicted (psi [rad], dw [rad/s]) per coil at time t [s]."""
        psi = np.array([p + w * (t_s - t0) if not math.isnan(t0) else 0.0
                        for p, w, t0 in zip(self.psi, self.dw, self.t_last)])
        return psi, np.array(self.dw)

    def update(self, t_s: float, z: np.ndarray | list, ok: bool = True) -> None:
        """One measurement: lock-in output z (ncoils, 3) complex [T] (an array or nested
        lists) at time t [s]."""
        if not ok:
            return
        rows = z.tolist() if isinstance(z, np.ndarray) else z  # Python complex: no small-array overhead
        for i, (a, b, c) in enumerate(rows):
            s = a * a + b * b + c * c
            amp2 = abs(a) ** 2 + abs(b) ** 2 + abs(c) ** 2
            if amp2 < self.min_amplitude**2:
                continue
            m = 0.5 * math.atan2(s.imag, s.real)
            if self.n[i] < 0:
                self.psi[i], self.dw[i], self.t_last[i], self.n[i] = m, 0.0, t_s, 0
                continue
            dt = t_s - self.t_last[i]
            if dt <= 0.0:
                continue
            pred = self.psi[i] + self.dw[i] * dt
            d = 2.0 * (m - pred)
            e = 0.5 * math.atan2(math.sin(d), math.cos(d))  # residual modulo pi
            k = self.n[i] + 1
            g = max(2.0 * (2 * k + 1) / ((k + 2) * (k + 1)), self.g_fade)  # expanding memory
            h = max(6.0 / ((k + 2) * (k + 1)), self.h_fade)  # ... then fading memory
            self.psi[i] = pred + g * e
            self.dw[i] += h * e / dt
            self.t_last[i] = t_s
            self.n[i] = k

    def state(self) -> tuple[list[float], list[float], list[float], list[bool]]:
        """Copies of (t_last [s], dw [rad/s], psi [rad], locked) per coil."""
        return self.t_last[:], self.dw[:], self.psi[:], [n >= 10 for n in self.n]

    def locked(self) -> np.ndarray:
        """True per coil once the track has had at least 10 updates."""
        return np.array([n >= 10 for n in self.n])
