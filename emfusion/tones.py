"""Whether a windowed least-squares fit separates the coils' tones.

The windowed demodulator (:mod:`emfusion.frontend.demodulator`) fits each coil's carrier
(sin, cos; with ``slope`` a linear amplitude change, with ``curvature`` a quadratic one)
plus a background polynomial over a window. Tones closer than ~2 / window_s leave the
design ill-conditioned: :func:`tone_inflation` measures it, :func:`window_problem` turns it
into the config check of ``[frontend] window_s``.
"""

from __future__ import annotations

import math

import numpy as np

MAX_TONE_INFLATION = 2.0  # refused above: the window cannot separate the coils' tones


def tone_inflation(freqs_hz, rate_hz: float, window_s: float, poly_order: int,
                   slope: bool, curvature: bool = False) -> float:
    """Worst variance inflation of a tone amplitude in the windowed LS demodulator's design
    (:mod:`emfusion.frontend.demodulator`): diag((A^T A)^-1) n / 2 of the sin/cos columns
    (1 for a tone alone in a long window), over a few window start times; inf if singular.
    Tones closer than ~2 / window_s (with amplitude slopes) are not separable. ``curvature``:
    with the u^2 amplitude terms of a refitted window (needs ``slope``)."""
    f = np.asarray(freqs_hz, dtype=float)
    n = round(window_s * rate_hz)
    m = 2 * len(f)
    k = m * (1 + slope + (slope and curvature)) + poly_order + 1
    if n <= k + 1:
        return math.inf
    worst = 0.0
    for t0 in (0.0, 0.13, 0.29, 0.41):
        t = t0 + np.arange(n) / rate_hz
        u = (t - t0 - 0.5 * window_s) / (0.5 * window_s)
        th = 2.0 * np.pi * t[:, None] * f[None, :]
        cols = [np.sin(th), np.cos(th)]
        if slope:
            cols += [np.sin(th) * u[:, None], np.cos(th) * u[:, None]]
            if curvature:
                cols += [np.sin(th) * (u * u)[:, None], np.cos(th) * (u * u)[:, None]]
        cols.append(np.polynomial.legendre.legvander(u, poly_order))
        A = np.concatenate(cols, axis=1)
        try:
            C = np.linalg.inv(A.T @ A)
        except np.linalg.LinAlgError:
            return math.inf
        worst = max(worst, float(np.max(np.diag(C)[:m])) * n / 2.0)
    return worst if math.isfinite(worst) and worst > 0 else math.inf


def window_problem(freqs_hz, rate_hz: float, window_s: float, poly_order: int,
                   slope: bool) -> str | None:
    """None if a window of ``window_s`` separates the tones (inflation at most
    ``MAX_TONE_INFLATION``), else why not and the shortest window that does (a window of
    0.25 s at 16/20/25 Hz with amplitude slopes inflates the tone variance ~50x, 0.1 s is
    singular: the estimators got no usable field)."""
    g = tone_inflation(freqs_hz, rate_hz, window_s, poly_order, slope)
    if g <= MAX_TONE_INFLATION:
        return None
    ok = next((w / 20 for w in range(1, 81) if tone_inflation(
        freqs_hz, rate_hz, w / 20, poly_order, slope) <= MAX_TONE_INFLATION), None)
    what = f"inflates their amplitude variance {g:.0f}x" if math.isfinite(g) else "is singular"
    hint = f"use window_s >= {ok:g}" if ok is not None else "no window up to 4 s does"
    if slope and tone_inflation(freqs_hz, rate_hz, window_s, poly_order, False) <= MAX_TONE_INFLATION:
        hint += " or ls_amplitude_slope = false"
    return (f"{window_s:g} s cannot separate the coil tones "
            f"{', '.join(f'{f:g}' for f in freqs_hz)} Hz at {rate_hz:g} Hz sampling (the "
            f"windowed fit {what}, limit {MAX_TONE_INFLATION:g}x); {hint}")
