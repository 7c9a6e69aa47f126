"""An exact point-mass (grid) filter for 2-state models: the reference posterior for the PF tests.

The model is the env's::

    x_{k+1} = Phi_dt(x_k, u_k) + dt w_k,   w_k ~ N(0, Sigma_w)      (RK4 flow, zero-order hold)
    y_{k+1} = h(x_{k+1}) + v_{k+1},        v ~ N(0, R)

The posterior density is kept on a regular 2-D grid, affine in the state
(``x = c + T xi``, ``xi`` on a square lattice), aligned with the current
posterior's principal axes and ``width`` standard deviations wide on each side.
One step (:meth:`GridFilter.update`) on a new grid chosen from the posterior it
produces:

1. *prediction*: the density at a new grid point ``x'`` is
   ``p(z) / |det dPhi/dx(z)|`` with ``z = Phi^{-1}(x')`` (the deterministic part of
   the transition: a backward RK4 step, the Jacobian's determinant by Liouville's
   formula ``exp(int div f dt)``), with ``p(z)`` from a
   cubic spline interpolation of the previous grid; then the convolution with the
   Gaussian ``N(0, dt^2 Sigma_w)``, exact in Fourier space (the grid is padded so
   that nothing wraps around);
2. *correction*: times the likelihood ``N(y; h(x'), R)`` and normalised.

The grid is chosen from the predicted moments, then rebuilt around the
posterior's moments until they agree with the grid's (so a sharp measurement on a
broad prior is still resolved), and the moments are sums over the grid. The
transition density's narrow width (``dt sqrt(Sigma_w)`` is often below the grid
spacing) is handled by the exact transport and the spectral convolution, where a
point-mass sum over ``N(x'; Phi(x_i), dt^2 Sigma_w)`` would need a grid far
finer than the posterior. Vectorised with numpy and scipy; a step costs tens of
milliseconds at 300 x 300 points.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import ndimage

__all__ = ["GridFilter"]

Drift = Callable[[np.ndarray, np.ndarray], np.ndarray]
Measure = Callable[[np.ndarray], np.ndarray]


def rk4(f: Drift, x: np.ndarray, u: np.ndarray, h: float, k: int) -> np.ndarray:
    """``k`` RK4 steps of ``h`` seconds of ``x' = f(x, u)`` on points ``x (N, 2)`` (``h < 0``: backward)."""
    for _ in range(k):
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


class GridFilter:
    """Point-mass filter of a 2-state model on an adaptive affine grid.

    :param f: the drift, vectorised: ``f(x (N, 2), u (m,)) -> (N, 2)``.
    :param h: the measurement, vectorised: ``h(x (N, 2)) -> (N, p)``.
    :param dt: sample time in s. :param substeps: RK4 steps per sample interval.
    :param process_cov: ``Sigma_w (2, 2)`` (noise on the derivative; per-step ``dt^2 Sigma_w``).
    :param meas_cov: ``R (p, p)``.
    :param n_grid: grid points per axis. :param width: half-width of the grid in posterior
        standard deviations along each principal axis.
    """

    def __init__(self, f: Drift, h: Measure, dt: float, process_cov: Any, meas_cov: Any, *, substeps: int = 1,
                 n_grid: int = 300, width: float = 8.0) -> None:
        self.f, self.h = f, h
        self.dt, self.k = float(dt), int(substeps)
        self.Qd = np.asarray(process_cov, dtype=np.float64) * self.dt**2
        R = np.atleast_2d(np.asarray(meas_cov, dtype=np.float64))
        self.G = np.linalg.inv(np.linalg.cholesky(R))  # G' G = R^-1
        self.n_grid, self.width = int(n_grid), float(width)
        self.xi = np.linspace(-self.width, self.width, self.n_grid)  # lattice coordinates per axis
        self.dxi = self.xi[1] - self.xi[0]

    # ------------------------------------------------------------------ grids
    def _frame(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(c, T)``: the grid centred on ``mean``, along ``cov``'s principal axes, in its sd units."""
        vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
        return np.asarray(mean, dtype=np.float64), vecs * np.sqrt(np.maximum(vals, 1e-300))

    def _points(self, c: np.ndarray, T: np.ndarray) -> np.ndarray:
        a, b = np.meshgrid(self.xi, self.xi, indexing="ij")
        return c + np.stack([a.ravel(), b.ravel()], axis=1) @ T.T

    def _divergence(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``div f`` at the points ``X (N, 2)``, by central differences."""
        eps = 1e-6 * (1.0 + np.abs(X).max())
        out = np.zeros(X.shape[0])
        for j in range(2):
            e = np.zeros(2)
            e[j] = eps
            out += (self.f(X + e, u)[:, j] - self.f(X - e, u)[:, j]) / (2.0 * eps)
        return out

    def _moments(self, p: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = p.ravel() / p.sum()
        m = w @ X
        d = X - m
        return m, (d * w[:, None]).T @ d

    # ------------------------------------------------------------------ API
    def reset(self, mean: Any, cov: Any) -> tuple[np.ndarray, np.ndarray]:
        """Start from the Gaussian prior ``N(mean, cov)``; returns its grid moments."""
        mean, cov = np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        self.c, self.T = self._frame(mean, cov)
        X = self._points(self.c, self.T)
        d = np.linalg.solve(np.linalg.cholesky(cov), (X - mean).T)
        self.p = np.exp(-0.5 * (d * d).sum(axis=0)).reshape(self.n_grid, self.n_grid)
        self.p /= self.p.sum() * abs(np.linalg.det(self.T)) * self.dxi**2  # a density in x
        self.mean, self.cov = self._moments(self.p, X)
        return self.mean, self.cov

    def _posterior(self, u: np.ndarray, y: np.ndarray | None, c: np.ndarray, T: np.ndarray) -> np.ndarray:
        """The posterior density on the grid ``(c, T)`` (a density in x, normalised)."""
        n, dt, k = self.n_grid, self.dt, self.k
        X = self._points(c, T)
        # deterministic transport: z = Phi^-1(x') (a backward RK4 step: the forward step's inverse up
        # to its local error), density p(z) / |det dPhi(z)|, log det dPhi = int div f dt (Liouville,
        # the midpoint rule)
        z = rk4(self.f, X, u, -dt / k, k)
        det = np.exp(dt * self._divergence(0.5 * (z + X), u))
        xi_old = np.linalg.solve(self.T, (z - self.c).T)  # old lattice coordinates
        idx = (xi_old + self.width) / self.dxi
        p = ndimage.map_coordinates(self.p, idx, order=3, mode="constant", cval=0.0, prefilter=True)
        p = (np.maximum(p, 0.0) / det).reshape(n, n)
        # process noise: convolution with N(0, Qd), in lattice index units, exact in Fourier space
        Ti = np.linalg.inv(T)
        S = Ti @ self.Qd @ Ti.T / self.dxi**2
        pad = int(np.ceil(8.0 * np.sqrt(max(S[0, 0], S[1, 1])))) + 2
        P = np.pad(p, pad)
        k0 = 2 * np.pi * np.fft.fftfreq(P.shape[0])[:, None]
        k1 = 2 * np.pi * np.fft.rfftfreq(P.shape[1])[None, :]
        mult = np.exp(-0.5 * (S[0, 0] * k0**2 + 2.0 * S[0, 1] * k0 * k1 + S[1, 1] * k1**2))
        P = np.fft.irfft2(np.fft.rfft2(P) * mult, s=P.shape)
        p = np.maximum(P[pad:pad + n, pad:pad + n], 0.0)
        # correction by the likelihood
        if y is not None:
            r = y[None, :] - self.h(X)
            q = r @ self.G.T
            ll = -0.5 * (q * q).sum(axis=1)
            p = p * np.exp(ll - ll.max()).reshape(n, n)
        return p / (p.sum() * abs(np.linalg.det(T)) * self.dxi**2)

    def update(self, u: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """One interval: ``u (m,)`` held, then the measurement ``y (p,)`` (NaN: none).

        :returns: the posterior mean ``(2,)`` and covariance ``(2, 2)``.
        """
        u = np.asarray(u, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        y = None if np.isnan(y).any() else y
        # first grid: the predicted moments (the old grid's mass pushed through the flow, plus Qd)
        Xold = self._points(self.c, self.T)
        m, S = self._moments(self.p, rk4(self.f, Xold, u, self.dt / self.k, self.k))
        c, T = self._frame(m, S + self.Qd)
        for _ in range(6):
            p = self._posterior(u, y, c, T)
            m, S = self._moments(p, self._points(c, T))
            # the grid's axes in posterior-sd units: accept once centred and scaled to within 20%
            Ti = np.linalg.inv(T)
            B = Ti @ S @ Ti.T
            ev = np.linalg.eigvalsh(B)
            off = Ti @ (m - c)
            if ev.min() > 1 / 1.2**2 and ev.max() < 1.2**2 and np.abs(off).max() < 0.2:
                break
            c, T = self._frame(m, S)
        self.c, self.T, self.p = c, T, p
        self.mean, self.cov = m, S
        return m, S
