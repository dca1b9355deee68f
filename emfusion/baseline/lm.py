"""Levenberg-Marquardt position solve of the paper (Eq. "solv_lm"), one front-end output at a time.

Unknowns x = (r_x, r_y, r_z, psi): the magnetometer position r in the dock frame D [m]
and the dock's yaw psi relative to the handshake frame H [rad]; the dock's pitch and roll
are fixed to zero (Section "Algorithm Implementation"). Measurements are the signed peak
field vectors of the coils in H, b_i (n, 3) [T]. Residual (in H, whitened by sigma):

    f_i = (Rz(psi) B_i(r) - b_i) / sigma,     B_i the dipole field of Eq. 1,

plus the range penalty f_4 of the paper. The printed f_4 is a 0/1 step at |r| = 2.5 m,
which has no gradient; we use the hinge w (|r| - r_max)_+ in its place (same feasible set,
usable by LM). Fields are expressed in units of sigma so the damping is scale-free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emfusion.config import MU0


@dataclass(frozen=True)
class LMResult:
    x: np.ndarray  # (4,) r_x, r_y, r_z [m], psi [rad]
    cost: float  # 0.5 * sum of squared whitened residuals
    iterations: int
    converged: bool


class DipoleLM:
    """Fast LM for the dipole model with analytic Jacobians (4 unknowns, 3n residuals).

    Parameters
    ----------
    moments : (n, 3) peak coil moment vectors in D [A m^2].
    mu_r : relative permeability.
    max_range_m : the f_4 range limit (paper: 2.5 m).
    penalty_weight : weight of the hinge penalty, in sigma units per metre.
    """

    def __init__(self, moments: np.ndarray, mu_r: float = 1.0, max_range_m: float = 2.5,
                 penalty_weight: float = 1e4, max_iterations: int = 30, tol: float = 1e-8,
                 step_tol: float = 1e-7):
        self.M = np.asarray(moments, dtype=float)
        self.k = MU0 * mu_r / (4.0 * np.pi)
        self.max_range = float(max_range_m)
        self.w = float(penalty_weight)
        self.max_iterations = int(max_iterations)
        self.tol = float(tol)
        self.step_tol2 = float(step_tol) ** 2
        self._eye = np.eye(3)

    def model(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dipole fields B_i(r) (n, 3) [T] and Jacobians dB_i/dr (n, 3, 3) at one point r (3,)."""
        M = self.M
        r2 = float(r @ r)
        inv5 = self.k * r2 ** -2.5
        mr = M @ r
        B = (3.0 * mr[:, None] * r - r2 * M) * inv5
        rm = r[:, None] * M[:, None, :]  # (n, 3, 3): r m_i^T
        J = rm + rm.transpose(0, 2, 1)
        J += (mr[:, None, None] * self._eye) - (5.0 / r2) * mr[:, None, None] * np.outer(r, r)
        J *= 3.0 * inv5
        return B, J

    def _residual(self, x: np.ndarray, b: np.ndarray, inv_sigma: np.ndarray, jac: bool):
        r, psi = x[:3], x[3]
        c, s = np.cos(psi), np.sin(psi)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        B, J = self.model(r)
        n3 = b.size
        f = np.empty(n3 + 1)
        f[:n3] = ((B @ Rz.T - b) * inv_sigma).ravel()  # rows: Rz B_i
        rn = float(np.sqrt(r @ r))
        over = rn - self.max_range
        f[n3] = self.w * over if over > 0 else 0.0
        if not jac:
            return f, None
        Jx = np.zeros((n3 + 1, 4))
        Jx[:n3, :3] = (np.matmul(Rz, J) * inv_sigma[:, :, None]).reshape(n3, 3)
        dRz = np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])
        Jx[:n3, 3] = ((B @ dRz.T) * inv_sigma).ravel()
        if over > 0:
            Jx[n3, :3] = self.w * r / rn
        return f, Jx

    def solve(self, b: np.ndarray, x0: np.ndarray, sigma: np.ndarray | float,
              fix_yaw: bool = False) -> LMResult:
        """Minimise 0.5 |f(x)|^2 from x0. b (n, 3) signed fields in H [T]; sigma [T] per entry.

        Stops when the step the damped normal equations predict would lower the cost by
        less than ``tol`` (in sigma^2 units) or moves less than ``step_tol`` (0.1 um / urad
        by default: far below the noise). ``self.last_information`` holds J^T J at the
        solution (the inverse Gauss-Newton covariance).
        """
        b = np.asarray(b, dtype=float)
        inv_sigma = np.broadcast_to(1.0 / np.asarray(sigma, dtype=float), b.shape)
        x = np.array(x0, dtype=float)
        f, J = self._residual(x, b, inv_sigma, True)
        cost = 0.5 * float(f @ f)
        lam = 1e-4
        cols = slice(0, 3) if fix_yaw else slice(0, 4)
        converged = False
        it = 0
        Jc = J[:, cols]
        A, g = Jc.T @ Jc, Jc.T @ f
        for it in range(1, self.max_iterations + 1):
            dA = np.diag(np.diag(A) + 1e-12)
            try:
                step = -np.linalg.solve(A + lam * dA, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            predicted = -float(g @ step) - 0.5 * float(step @ A @ step)
            if predicted < self.tol or float(step @ step) < self.step_tol2:
                converged = True
                break
            xn = x.copy()
            xn[cols] += step
            if xn[:3] @ xn[:3] < 1e-6:  # never step onto the singular beacon centre
                lam *= 10.0
                continue
            fn, Jn = self._residual(xn, b, inv_sigma, True)
            cn = 0.5 * float(fn @ fn)
            if cn < cost:
                x, f, J, cost = xn, fn, Jn, cn
                Jc = J[:, cols]
                A, g = Jc.T @ Jc, Jc.T @ f
                lam = max(lam * 0.1, 1e-9)
            else:
                lam *= 10.0
                if lam > 1e8:
                    converged = True  # no descent direction left: at the minimum
                    break
        self.last_information = J.T @ J
        return LMResult(x, cost, it, converged)

    def covariance(self, x: np.ndarray, b: np.ndarray, sigma: np.ndarray | float) -> np.ndarray:
        """Gauss-Newton covariance (J^T J)^-1 of x (4, 4) at x (sigma-whitened); after
        :meth:`solve`, ``inv(self.last_information)`` is the same at the solution."""
        b = np.asarray(b, dtype=float)
        inv_sigma = np.broadcast_to(1.0 / np.asarray(sigma, dtype=float), b.shape)
        _, J = self._residual(np.asarray(x, dtype=float), b, inv_sigma, True)
        return np.linalg.pinv(J.T @ J)
