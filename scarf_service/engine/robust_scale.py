"""The small robust log-scale solver shared by frame-scale and submap-scale optimization.

Both optimizers solve for log-scales ``a`` (``s = exp(a)``) with poses fixed, from many residuals that are
evaluated in numpy. GTSAM sees each group of residuals (a connected component of frames, a link between two
submaps) as ONE ``gtsam.CustomFactor`` over its k log-scales whose linearization is compressed to k + 1 rows:
with the group's cost ``c = |e|^2``, gradient ``g = J^T e`` and Gauss-Newton Hessian ``H = J^T J`` (IRLS Huber
weights recomputed from the current residuals at every linearization, as GTSAM's robust noise models do),
``L L^T = H`` gives the rows ``[L^T; 0]`` and the residual ``[L^-1 g; sqrt(c - |L^-1 g|^2)]``: the same cost,
gradient and Hessian as the full system, so GTSAM eliminates k + 1 rows instead of one per residual.

Here: connected components of the match / link graph (union-find), the Huber kernel, the last-value memo
(GTSAM's Levenberg-Marquardt evaluates the error at an accepted step, then linearizes at the same values),
the compressed factor and the Levenberg-Marquardt call.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Iterable, Sequence
from typing import Generic, TypeVar

import gtsam
import numpy as np

N = TypeVar("N", bound=Hashable)
R = TypeVar("R")

#: (cost |e|^2, gradient J^T e (k,), Gauss-Newton Hessian J^T J (k, k)) of one factor's whitened residuals;
#: for k <= 2 the gradient and Hessian may be plain nested tuples of floats (cheaper than arrays).
NormalEquations = tuple[float, np.ndarray | Sequence[float], np.ndarray | Sequence[Sequence[float]]]


def connected_components(nodes: Sequence[N], edges: Iterable[tuple[N, N]]) -> list[list[N]]:
    """Connected components of an undirected graph (union-find, one step per edge): each component lists its
    nodes in ``nodes`` order, components ordered by their first node in ``nodes``."""
    parent = {n: n for n in nodes}

    def find(x: N) -> N:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[rb] = ra
    groups: dict[N, list[N]] = {}
    for n in nodes:
        groups.setdefault(find(n), []).append(n)
    return list(groups.values())


def huber(norms: np.ndarray, k: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Huber kernel on residual norms ``(M,)`` (k: threshold, same units; None: least squares) ->
    (``2 rho(n)`` (M,), IRLS weight ``psi(n) / n`` (M,), 1 inside the threshold, ``k / n`` beyond)."""
    if k is None:
        return norms * norms, np.ones_like(norms)
    inl = norms <= k
    return (np.where(inl, norms * norms, 2.0 * k * norms - k * k),
            np.where(inl, 1.0, k / np.maximum(norms, 1e-300)))


def huber_sqrt_weights(norms: np.ndarray, k: float) -> np.ndarray:
    """Square roots ``(M,)`` of the Huber IRLS weights of residual norms ``(M,)`` (multiply the residual
    rows with them)."""
    return np.sqrt(k / np.maximum(norms, k))


class LastValueMemo(Generic[R]):
    """``fn(x)`` remembered for the last ``x`` (a float64 vector, compared by its bytes). Callers only read
    the returned value."""

    def __init__(self, fn: Callable[[np.ndarray], R]) -> None:
        self._fn = fn
        self._key: bytes | None = None
        self._value: R | None = None

    def __call__(self, x: np.ndarray) -> R:
        key = np.asarray(x, np.float64).tobytes()
        if self._key != key or self._value is None:
            self._value = self._fn(x)
            self._key = key
        return self._value


def compressed_rows(cost: float, g: np.ndarray | Sequence[float], H: np.ndarray | Sequence[Sequence[float]],
                    ridge: float = 0.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """The k + 1 rows equivalent to a least-squares system with ``cost`` = |e|^2, gradient ``g`` (k,) and
    Gauss-Newton Hessian ``H`` (k, k) -> (residual (k + 1,), the Jacobian's k columns, each (k + 1, 1), as
    GTSAM takes them). ``ridge``: added to H's diagonal, relative to its trace (0: none). For k <= 2 the
    Cholesky factor is written out in scalars (the factor of one submap link, evaluated thousands of
    times), else LAPACK."""
    k = len(g)
    if k <= 2:  # Python floats: a few hundred ns instead of LAPACK's per-call overhead
        gl = g.tolist() if isinstance(g, np.ndarray) else g
        Hl = H.tolist() if isinstance(H, np.ndarray) else H
        g00 = Hl[0][0]
        g11 = Hl[1][1] if k == 2 else 0.0
        rid = ridge * max(g00 + g11, 1e-300) if ridge else 0.0
        l00 = math.sqrt(g00 + rid)
        top0 = gl[0] / l00
        if k == 1:
            return np.array([top0, math.sqrt(max(cost - top0 * top0, 0.0))]), [np.array([[l00], [0.0]])]
        l10 = Hl[0][1] / l00
        l11 = float(np.sqrt(g11 + rid - l10 * l10))  # (NaN, not an exception, if H is not positive definite)
        top1 = (gl[1] - l10 * top0) / l11
        last = math.sqrt(max(cost - (top0 * top0 + top1 * top1), 0.0))
        return np.array([top0, top1, last]), [np.array([[l00], [0.0], [0.0]]), np.array([[l10], [l11], [0.0]])]
    out = np.zeros(k + 1)
    J = np.zeros((k + 1, k))
    Ha = np.asarray(H, np.float64)
    if ridge:
        Ha = Ha + ridge * max(float(np.trace(Ha)), 1e-300) * np.eye(k)
    L = np.linalg.cholesky(Ha)
    top = np.linalg.solve(L, np.asarray(g, np.float64))
    out[:k] = top
    out[k] = np.sqrt(max(cost - float(top @ top), 0.0))
    J[:k] = L.T
    return out, [J[:, c: c + 1].copy() for c in range(k)]


def compressed_factor(keys: Sequence[int], read: Callable[[gtsam.Values], np.ndarray],
                      cost: Callable[[np.ndarray], float], linearize: Callable[[np.ndarray], NormalEquations],
                      ridge: float = 0.0) -> gtsam.CustomFactor:
    """One GTSAM factor over the log-scales ``keys`` (k of them) that hands GTSAM ``compressed_rows``.

    read: the factor's log-scales (k,) from GTSAM's values. cost: |e|^2 at them (an error-only evaluation);
    linearize: (cost, gradient, Hessian) at them. Both are called once per evaluation; memoize them
    (``LastValueMemo``) where the linearization follows an evaluation at the same values."""
    k = len(keys)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        x = read(values)
        if H is None:
            out = np.zeros(k + 1)
            out[k] = np.sqrt(cost(x))
            return out
        out, columns = compressed_rows(*linearize(x), ridge=ridge)
        for c, col in enumerate(columns):  # (GTSAM's JacobianVector: one block per key)
            H[c] = col
        return out

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(k + 1), list(keys), error)


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, *, max_iterations: int,
                        relative_tol: float, absolute_tol: float) -> tuple[gtsam.Values, int]:
    """Solve ``graph`` from ``initial`` -> (solution, iterations)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tol)
    params.setAbsoluteErrorTol(absolute_tol)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = optimizer.optimize()
    return result, int(optimizer.iterations())
