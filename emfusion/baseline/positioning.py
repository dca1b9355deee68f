"""The paper's positioning (Algorithm 2) on signed lock-in outputs: LM, gating, moving average.

Per front-end output (signed coil fields b_i in the handshake frame H, from the paper's
lock-in and its phase-sign logic) this runs, in order:

1. activation: solve only when the beacon is heard. Default: the strongest component's
   signal-to-noise ratio |b| / sigma >= ``limits.activation_snr``; with ``paper_threshold``
   the printed rule "some |B'| > 0.03 G", which cannot fire at the 1.4 m handshake
   (2-5 mG there, see docs/paper-corrections.md);
2. LM over (r, psi) (:mod:`emfusion.baseline.lm`), warm-started from the previous solution,
   initialised from the handshake (r0, psi = 0: H is the dock frame at the handshake);
3. outlier rejection: a solution further than v_max (t - t_acc) + 4 sigma_d from the last
   accepted one is dropped (sigma_d: std of the difference of two solutions, from the LM
   covariance; the paper's bare v_max dt would reject most noise at 200 Hz: 0.75 mm per
   sample against ~4 mm of noise at 0.6 m); since the allowance grows with the time since
   the last accepted solution, the gate cannot lock itself out;
4. the mean of the last ``window`` accepted solutions (paper: 50) is the estimate.

Readings of the paper we had to choose (it does not state them): one solution per lock-in
output sample at the magnetometer rate (200 Hz), so the 50-solution average spans 0.25 s
and "600 solutions per point" is 3 s; the range penalty f_4 as a hinge (see lm.py).
``delay_s`` shifts the output stamps back by the lock-in low-pass group delay: the
"lag-compensated" row that separates lag from noise.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from emfusion.baseline.lm import DipoleLM
from emfusion.config import Config


@dataclass(frozen=True)
class BaselineOptions:
    window: int = 50  # moving-average length [solutions] (paper: 50)
    paper_threshold: bool = False  # use the printed 0.03 G activation threshold
    delay_s: float = 0.0  # stamps shifted back by this (lock-in group delay compensation)
    gate_sigma: float = 4.0  # rejection margin in sigma_d on top of v_max dt


@dataclass
class BaselineResult:
    """Estimates at every solved output: t_ns (N,), r (N, 3) averaged position in D [m],
    r_raw (N, 3) the single LM solution, yaw (N,) dock yaw in H [rad], cov (N, 4, 4) of one
    LM solution (x, y, z, psi), accepted (N,) passed the gate, n_rejected, n_inactive."""

    t_ns: np.ndarray
    r: np.ndarray
    r_raw: np.ndarray
    yaw: np.ndarray
    cov: np.ndarray
    accepted: np.ndarray
    n_rejected: int
    n_inactive: int


class BaselinePositioner:
    """Streaming Algorithm 2: feed signed fields one output at a time with :meth:`update`."""

    def __init__(self, cfg: Config, r0: np.ndarray, options: BaselineOptions = BaselineOptions()):
        self.cfg = cfg
        self.opt = options
        self.lm = DipoleLM(cfg.beacon.moments, cfg.beacon.mu_r, cfg.limits.detection_range_m)
        self.x = np.r_[np.asarray(r0, dtype=float), 0.0]
        self._acc: deque[np.ndarray] = deque(maxlen=options.window)
        self._t_acc: int | None = None
        self.n_rejected = 0
        self.n_inactive = 0

    def active(self, b: np.ndarray, sigma: np.ndarray) -> bool:
        if self.opt.paper_threshold:
            return bool(np.max(np.abs(b)) > self.cfg.limits.activation_threshold_tesla)
        return bool(np.max(np.abs(b) / sigma) >= self.cfg.limits.activation_snr)

    def update(self, t_ns: int, b: np.ndarray, sigma: np.ndarray):
        """One output: b (n, 3) signed fields in H [T], sigma (n, 3) their std [T].

        Returns (r_avg, r_raw, yaw, cov, accepted) or None when inactive.
        """
        sigma = np.maximum(np.asarray(sigma, dtype=float), 1e-15)
        if not np.all(np.isfinite(b)) or not self.active(b, sigma):
            self.n_inactive += 1
            return None
        res = self.lm.solve(b, self.x, sigma)
        try:
            cov = np.linalg.inv(self.lm.last_information)
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(self.lm.last_information)
        r = res.x[:3]
        accepted = True
        if self._t_acc is not None:
            dt = (t_ns - self._t_acc) * 1e-9
            sigma_d = np.sqrt(2.0 * np.trace(cov[:3, :3]))
            allow = self.cfg.limits.max_speed_m_s * dt + self.opt.gate_sigma * sigma_d
            accepted = bool(np.linalg.norm(r - self._acc[-1]) <= allow)
        if accepted:
            self.x = res.x
            self._acc.append(r.copy())
            self._t_acc = t_ns
        else:
            self.n_rejected += 1
        r_avg = np.mean(self._acc, axis=0) if self._acc else r
        return r_avg, r, float(self.x[3]), cov, accepted


def run_baseline(cfg: Config, t_ns: np.ndarray, b: np.ndarray, sigma: np.ndarray, r0: np.ndarray,
                 options: BaselineOptions = BaselineOptions(), progress: bool = False) -> BaselineResult:
    """Algorithm 2 over a series of signed fields b (N, n, 3) [T] with std sigma (N, n, 3)."""
    pos = BaselinePositioner(cfg, r0, options)
    out_t, out_r, out_raw, out_yaw, out_cov, out_acc = [], [], [], [], [], []
    shift = round(options.delay_s * 1e9)
    it = range(len(t_ns))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="baseline LM", unit="sol", mininterval=0.5)
    for k in it:
        o = pos.update(int(t_ns[k]), b[k], sigma[k])
        if o is None:
            continue
        r_avg, r, yaw, cov, acc = o
        out_t.append(int(t_ns[k]) - shift)
        out_r.append(r_avg)
        out_raw.append(r)
        out_yaw.append(yaw)
        out_cov.append(cov)
        out_acc.append(acc)
    n = len(out_t)
    return BaselineResult(
        t_ns=np.asarray(out_t, dtype=np.int64),
        r=np.asarray(out_r).reshape(n, 3),
        r_raw=np.asarray(out_raw).reshape(n, 3),
        yaw=np.asarray(out_yaw),
        cov=np.asarray(out_cov).reshape(n, 4, 4),
        accepted=np.asarray(out_acc, dtype=bool),
        n_rejected=pos.n_rejected,
        n_inactive=pos.n_inactive,
    )
