"""Non-negative quadratic minimisation: Lawson & Hanson's active-set NNLS on the normal equations.

The response calibration (``processing.hdr.debevec1997``) solves for the increments of the log
inverse response between knots, each at least a small positive delta; substituting d = delta + e
leaves min 0.5 e^T H e - f^T e subject to e >= 0, which this solves.
"""
from __future__ import annotations

import numpy as np


def nnls_quadratic(h: np.ndarray, f: np.ndarray, max_iter: int | None = None) -> np.ndarray:
    """Minimise 0.5 x^T H x - f^T x subject to x >= 0 (H symmetric positive definite).

    Lawson & Hanson's active-set method (Solving Least Squares Problems, 1974, ch. 23) on the normal
    equations, warm-started from the unconstrained solution's positive set.
    """
    n = len(f)
    h = np.asarray(h, np.float64)
    f = np.asarray(f, np.float64)
    tol = 1e-12 * max(float(np.abs(f).max()), 1e-300) * n
    z = np.linalg.solve(h, f)
    if (z > 0).all():
        return z
    x = np.zeros(n)
    passive = z > 0
    x = _inner(h, f, passive, x)
    for _ in range(max_iter or 3 * n):
        grad = f - h @ x
        cand = ~passive & (grad > tol)
        if not cand.any():
            break
        passive[int(np.argmax(np.where(cand, grad, -np.inf)))] = True
        x = _inner(h, f, passive, x)
    return np.maximum(x, 0.0)


def _inner(h, f, passive, x):
    """Lawson-Hanson inner loop: from feasible x, solve on the passive set, stepping back to x >= 0."""
    for _ in range(len(f) + 1):
        idx = np.flatnonzero(passive)
        z = np.zeros_like(x)
        if len(idx) == 0:
            return z
        z[idx] = np.linalg.solve(h[np.ix_(idx, idx)], f[idx])
        if (z[idx] > 0).all():
            return z
        neg = passive & (z <= 0)
        alpha = float(np.min(x[neg] / np.maximum(x[neg] - z[neg], 1e-300)))
        x = x + alpha * (z - x)
        passive &= x > 1e-15
        passive &= ~(neg & (x <= 1e-15))
        x[~passive] = 0.0
    return x
