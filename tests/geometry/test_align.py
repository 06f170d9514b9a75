"""Umeyama / Sim(3) helpers against exactly known transforms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scarf_service.errors import GeometryError
from scarf_service.geometry.align import (
    Sim3Result,
    sim3_apply,
    sim3_compose,
    sim3_inverse,
    sim3_matrix,
    sim3_scale,
    umeyama,
)

Known = tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]


def _known(seed: int, n: int = 100, s: float = 1.7) -> Known:
    rng = np.random.default_rng(seed)
    src = rng.uniform(-3, 3, size=(n, 3))
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.uniform(-10, 10, size=3)
    return src, s * src @ R.T + t, s, R, t


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_exact_sim3(seed: int) -> None:
    src, dst, s, R, t = _known(seed, s=0.3 + seed)
    r = umeyama(src, dst)
    assert isinstance(r, Sim3Result)
    assert r.s == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(r.R, R, atol=1e-12)
    np.testing.assert_allclose(r.t, t, atol=1e-10)
    np.testing.assert_allclose(r.apply(src), dst, atol=1e-10)
    assert np.linalg.det(r.R) == pytest.approx(1.0)


def test_umeyama_rigid_ignores_scale() -> None:
    src, dst, _, R, t = _known(7, s=1.0)
    r = umeyama(src, dst, with_scale=False)
    assert r.s == 1.0
    np.testing.assert_allclose(r.R, R, atol=1e-12)
    np.testing.assert_allclose(r.t, t, atol=1e-10)
    # With a true scale of 2 the rigid fit keeps s = 1 but still finds the rotation.
    src, dst, _, R, _ = _known(8, s=2.0)
    r = umeyama(src, dst, with_scale=False)
    assert r.s == 1.0
    np.testing.assert_allclose(r.R, R, atol=1e-12)


def test_umeyama_minimal_three_points() -> None:
    src, dst, s, R, _ = _known(3, n=3, s=4.0)
    r = umeyama(src, dst)
    assert r.s == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(r.R, R, atol=1e-9)


def test_umeyama_with_noise_is_close_and_optimal() -> None:
    src, dst, s, R, t = _known(11, n=2000, s=2.0)
    rng = np.random.default_rng(12)
    noisy = dst + rng.normal(scale=0.01, size=dst.shape)
    r = umeyama(src, noisy)
    assert r.s == pytest.approx(s, rel=1e-3)
    assert np.degrees(np.arccos(np.clip((np.trace(r.R.T @ R) - 1) / 2, -1, 1))) < 0.05
    np.testing.assert_allclose(r.t, t, atol=5e-3)
    # Least-squares optimality: perturbing the solution never lowers the cost.
    cost = np.sum((noisy - r.apply(src)) ** 2)
    for k in range(20):
        d = Rotation.from_rotvec(rng.normal(scale=1e-3, size=3)).as_matrix()
        pert = Sim3Result(r.s * (1 + 1e-3 * rng.normal()), d @ r.R, r.t + 1e-3 * rng.normal(size=3))
        assert np.sum((noisy - pert.apply(src)) ** 2) >= cost, k


def test_umeyama_weights_ignore_outliers() -> None:
    src, dst, s, R, t = _known(21, n=60, s=0.5)
    bad = dst.copy()
    bad[:10] += 5.0
    w = np.ones(60)
    w[:10] = 0.0
    r = umeyama(src, bad, weights=w)
    assert r.s == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(r.R, R, atol=1e-12)
    np.testing.assert_allclose(r.t, t, atol=1e-10)
    # Integer weights equal repeated points.
    w2 = np.random.default_rng(0).integers(1, 4, size=60).astype(float)
    noisy = dst + np.random.default_rng(1).normal(scale=0.05, size=dst.shape)
    rw = umeyama(src, noisy, weights=w2)
    rep = umeyama(np.repeat(src, w2.astype(int), 0), np.repeat(noisy, w2.astype(int), 0))
    assert rw.s == pytest.approx(rep.s, rel=1e-12)
    np.testing.assert_allclose(rw.R, rep.R, atol=1e-12)
    np.testing.assert_allclose(rw.t, rep.t, atol=1e-12)


def test_umeyama_never_returns_reflection() -> None:
    src, _, _, _, _ = _known(5, n=50)
    mirrored = src * np.array([1.0, 1.0, -1.0])
    r = umeyama(src, mirrored)
    assert np.linalg.det(r.R) == pytest.approx(1.0)


def test_umeyama_planar_points_are_fine() -> None:
    rng = np.random.default_rng(4)
    src = np.c_[rng.uniform(-1, 1, (30, 2)), np.zeros(30)]
    R = Rotation.random(random_state=4).as_matrix()
    r = umeyama(src, 3.0 * src @ R.T + 1.0)
    np.testing.assert_allclose(r.R, R, atol=1e-10)
    assert r.s == pytest.approx(3.0)


_RNG = np.random.default_rng(2)


@pytest.mark.parametrize(
    ("src", "dst", "message"),
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), "at least 3"),
        (np.ones((5, 3)), np.random.default_rng(0).normal(size=(5, 3)), "coincident"),
        (np.random.default_rng(0).normal(size=(5, 3)), np.ones((5, 3)) * 2.0, "coincident"),
        (np.outer(np.arange(6.0), [1.0, 2.0, 3.0]), _RNG.normal(size=(6, 3)), "collinear"),
        (_RNG.normal(size=(6, 3)), np.outer(np.arange(6.0), [0.0, 1.0, 0.0]), "collinear"),
        (np.zeros((4, 3)), np.zeros((5, 3)), "shape"),
        (np.full((4, 3), np.nan), np.zeros((4, 3)), "non-finite"),
    ],
)
def test_umeyama_degenerate_raises(src: np.ndarray, dst: np.ndarray, message: str) -> None:
    with pytest.raises(GeometryError, match=message):
        umeyama(src, dst)


def test_umeyama_bad_weights_raise() -> None:
    src, dst, *_ = _known(0, n=5)
    with pytest.raises(GeometryError, match="weights"):
        umeyama(src, dst, weights=-np.ones(5))
    with pytest.raises(GeometryError, match="positive weight"):
        umeyama(src, dst, weights=np.array([1.0, 1.0, 0.0, 0.0, 0.0]))


def test_sim3_helpers_batched() -> None:
    rng = np.random.default_rng(9)
    s = rng.uniform(0.2, 5.0, size=(4, 2))
    R = Rotation.random(8, random_state=9).as_matrix().reshape(4, 2, 3, 3)
    t = rng.normal(size=(4, 2, 3))
    S = sim3_matrix(s, R, t)
    assert S.shape == (4, 2, 4, 4)
    np.testing.assert_allclose(sim3_scale(S), s, rtol=1e-12)
    eye = np.broadcast_to(np.eye(4), S.shape)
    np.testing.assert_allclose(sim3_compose(S, sim3_inverse(S)), eye, atol=1e-12)
    np.testing.assert_allclose(sim3_compose(sim3_inverse(S), S), eye, atol=1e-12)
    p = rng.normal(size=(10, 3))
    A, B = S[0, 0], S[1, 1]
    np.testing.assert_allclose(sim3_apply(sim3_compose(A, B), p), sim3_apply(A, sim3_apply(B, p)), atol=1e-12)
    np.testing.assert_allclose(sim3_apply(A, p), s[0, 0] * p @ R[0, 0].T + t[0, 0], atol=1e-12)
    np.testing.assert_allclose(sim3_apply(sim3_inverse(A), sim3_apply(A, p)), p, atol=1e-12)
    # Umeyama recovers a helper-built transform, and its matrix round-trips through the helpers.
    r = umeyama(p, sim3_apply(A, p))
    np.testing.assert_allclose(r.matrix, A, atol=1e-12)
    with pytest.raises(GeometryError):
        sim3_apply(S, p)
