"""The One Euro filter (Casiez, Roussel, Vogel, CHI 2012), vectorised over sensors.

A first-order low-pass whose cutoff rises with speed: ``cutoff = min_cutoff + beta *
|speed|``; still sensors are smoothed hard, fast ones follow with little lag. At rest
its delay is about ``1 / (2 pi min_cutoff)`` seconds, the figure reported as the added
delay. Orientations are filtered as quaternion components kept in one hemisphere, then
normalised (a good approximation for the small steps between frames).
"""

from __future__ import annotations

import math

import numpy as np

# ufunc reductions called directly: ndarray.any goes through a Python wrapper that costs
# more than the work on a dozen flags
_any = np.logical_or.reduce


class OneEuroFilter:
    """Filters arrays of shape (N, D) (N sensors, D components) sample by sample."""

    def __init__(self, min_cutoff: float = 1.0, beta: float = 0.0, d_cutoff: float = 1.0,
                 quaternion: bool = False) -> None:
        if min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise ValueError("One Euro filter needs min_cutoff > 0, d_cutoff > 0, beta >= 0")
        self.min_cutoff = float(min_cutoff)
        self.beta = float(beta)
        self.d_cutoff = float(d_cutoff)
        self.quaternion = quaternion
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._t: float | None = None

    @property
    def delay_s(self) -> float:
        """The delay added to a still or slow signal (seconds)."""
        return 1.0 / (2.0 * math.pi * self.min_cutoff)

    def reset(self) -> None:
        self._x = self._dx = self._t = None

    def __call__(self, x: np.ndarray, t: float, valid: np.ndarray | None = None) -> np.ndarray:
        """The filtered value of ``x`` (N, D) at time ``t``; invalid rows restart."""
        x = np.asarray(x, dtype=float)
        if self._x is None or self._dx is None or self._t is None or t <= self._t:
            self._x = x.copy()
            self._dx = np.zeros_like(x)
            self._t = t
            return self._x.copy()
        if self.quaternion:
            flip = _row_dot(x, self._x) < 0
            if _any(flip, axis=None):
                x = np.where(flip, -x, x)
        dt = t - self._t
        step = x - self._x
        # the derivative's alpha, 1 / (1 + tau / dt) with tau = 1 / (2 pi d_cutoff)
        dx_hat = self._dx + 1.0 / (1.0 + 1.0 / (2.0 * math.pi * self.d_cutoff) / dt) * (
            step / dt - self._dx)
        speed = np.sqrt(_row_dot(dx_hat, dx_hat))
        # alpha = 1 / (1 + tau / dt) with tau = 1 / (2 pi cutoff): k / (k + 1), k = 2 pi dt cutoff
        k = (self.min_cutoff + self.beta * speed) * (2.0 * math.pi * dt)
        x_hat = self._x + k / (k + 1.0) * step
        if self.quaternion:
            x_hat /= np.sqrt(_row_dot(x_hat, x_hat))
        if valid is not None:
            restart = ~np.asarray(valid, dtype=bool)
            if _any(restart, axis=None):
                x_hat[restart] = x[restart]
                dx_hat[restart] = 0.0
        self._x, self._dx, self._t = x_hat, dx_hat, t
        return x_hat.copy()


def _row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products (..., 1) of ``a`` and ``b`` (..., D), in two calls (no
    einsum: its Python layers cost more than the work on a dozen rows)."""
    return np.add.reduce(np.multiply(a, b), axis=-1, keepdims=True)
