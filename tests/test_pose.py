"""Tests of ikmp.pose: quaternion algebra, the tangent chart, PoseKMP and the dual-arm chain.

Independent references: ``scipy.spatial.transform.Rotation`` for every rotation (products,
rotation vectors, angles, means, Jacobians by finite differences) and the direct solve of eq. (1)
in ``kmp_reference`` for the models.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from kmp_reference import Eq5Model, Params, direct_predict, gaussian_product, half_min_spacing
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

import ikmp
from ikmp import pose as P
from ikmp.datasets import transport

MODELS = ("instant", "batch", "mixture")


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread() -> Any:
    """Small dense problems on a shared 2-core machine: several BLAS threads only slow them."""
    with threadpool_limits(1):
        yield


# --------------------------------------------------------------------------- helpers
def rot(q: np.ndarray) -> Rotation:
    """scipy rotation of quaternions in the order w, x, y, z."""
    return Rotation.from_quat(np.roll(np.asarray(q, dtype=float), -1, axis=-1))


def wxyz(r: Rotation) -> np.ndarray:
    """Quaternions (w, x, y, z) of a scipy rotation."""
    return np.roll(r.as_quat(), 1, axis=-1)


def same_sign(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``q`` flipped into ``ref``'s hemisphere, sample by sample (written here, not the library)."""
    d = np.sum(q * ref, axis=-1, keepdims=True)
    return np.where(d < 0, -q, q)


def random_quats(n: int, seed: int) -> np.ndarray:
    q = wxyz(Rotation.random(n, random_state=seed))
    flip = np.random.default_rng(seed).random(n) < 0.5
    q[flip] *= -1.0  # both hemispheres
    return q


def smooth_pose_demos(
    n_demos: int, T: int, seed: int, base: Rotation, spread: float = 0.5
) -> list[np.ndarray]:
    """Pose demos (T, 7): smooth positions, orientations ``base * exp(v(t))`` with |v| <~ spread,
    quaternion signs flipped at random (whole demos and partway)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, T)
    out = []
    for h in range(n_demos):
        a = 1.0 + 0.05 * rng.standard_normal(3)
        pos = np.stack(
            [0.3 * a[0] * np.sin(np.pi * t), 0.2 * a[1] * np.cos(np.pi * t), 0.1 * a[2] * t], 1
        )
        pos += 0.002 * rng.standard_normal((T, 3))
        v = spread * np.stack([np.sin(np.pi * t + 0.3 * h), 0.5 * t, 0.3 * np.cos(2 * t)], 1)
        v += 0.01 * rng.standard_normal((T, 3))
        q = wxyz(base * Rotation.from_rotvec(v))
        if h % 2 == 1:
            q = -q
        if h == 2:
            q[T // 2 :] *= -1.0
        out.append(np.hstack([pos, q]))
    return out


def flip(pose: np.ndarray) -> np.ndarray:
    """The same pose with its quaternion negated."""
    out = np.array(pose, dtype=float)
    out[..., 3:] *= -1.0
    return out


def extent(poses: list[np.ndarray]) -> float:
    """Size of the demonstrated positions: the diagonal of their bounding box (m)."""
    p = np.concatenate([x[:, :3] for x in poses])
    return float(np.linalg.norm(np.ptp(p, axis=0)))


# --------------------------------------------------------------------------- quaternion algebra
def test_multiply_and_conjugate_match_scipy() -> None:
    p, q = random_quats(64, 1), random_quats(64, 2)
    pq = P.quat_multiply(p, q)
    assert_allclose(np.linalg.norm(pq, axis=1), 1.0, rtol=0, atol=1e-14)
    assert_allclose(
        rot(pq).as_matrix(), rot(p).as_matrix() @ rot(q).as_matrix(), rtol=0, atol=1e-13
    )
    # Hamilton product exactly, sign included: scipy's composition is the same product
    assert_allclose(pq, same_sign(wxyz(rot(p) * rot(q)), pq), rtol=0, atol=1e-14)
    assert_allclose(P.quat_multiply(p[0], q[0]), pq[0])  # single quaternions broadcast
    assert_allclose(
        rot(P.quat_conjugate(p)).as_matrix(), rot(p).inv().as_matrix(), rtol=0, atol=1e-14
    )
    assert_allclose(
        P.quat_multiply(p, P.quat_conjugate(p)), np.tile(P.IDENTITY, (64, 1)), rtol=0, atol=1e-15
    )


def test_exp_matches_scipy() -> None:
    rng = np.random.default_rng(3)
    axes = rng.standard_normal((40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-14, 1e-8, 1e-3, np.pi - 1e-9, np.pi], rng.uniform(0, 10, 34)])
    v = axes * angles[:, None]
    q = P.quat_exp(v)
    assert q.shape == (40, 4)
    assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=1e-15)
    ref = wxyz(Rotation.from_rotvec(v))
    assert_allclose(q, same_sign(ref, q), rtol=0, atol=1e-14)
    assert_allclose(P.quat_exp(np.zeros(3)), P.IDENTITY)
    # exact (w, xyz) = (cos(theta/2), sin(theta/2) u)
    assert_allclose(q[:, 0], np.cos(angles / 2), rtol=0, atol=1e-15)
    assert_allclose(q[:, 1:], np.sin(angles / 2)[:, None] * axes, rtol=0, atol=1e-15)


def test_log_matches_scipy() -> None:
    rng = np.random.default_rng(4)
    q = random_quats(50, 4)
    # tiny rotations, rotations near pi (w ~ 0, both signs), non-unit norms
    u = rng.standard_normal((6, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    tiny = np.hstack([np.ones((3, 1)), 1e-10 * u[:3]])
    near_pi = np.hstack([np.array([[1e-9], [-1e-9], [1e-6]]), u[3:]])
    q = np.concatenate([q, tiny, near_pi])
    q_raw = q * rng.uniform(0.2, 5.0, (len(q), 1))
    v = P.quat_log(q_raw)
    assert v.shape == (len(q), 3)
    assert np.all(np.linalg.norm(v, axis=1) <= np.pi + 1e-15)
    assert_allclose(v, Rotation.from_quat(np.roll(q, -1, axis=1)).as_rotvec(), rtol=0, atol=1e-12)
    assert_allclose(v[50:53], 2e-10 * u[:3], rtol=1e-12)  # full precision near the identity
    assert_allclose(P.quat_log(-q_raw), v, rtol=0, atol=0)  # q and -q: the same rotation vector


def test_exp_log_round_trip() -> None:
    rng = np.random.default_rng(5)
    v = rng.standard_normal((200, 3))
    v *= (rng.uniform(0, np.pi - 1e-6, 200) / np.linalg.norm(v, axis=1))[:, None]
    assert_allclose(P.quat_log(P.quat_exp(v)), v, rtol=0, atol=1e-12)
    q = random_quats(200, 6)
    back = P.quat_exp(P.quat_log(q))
    assert_allclose(back, same_sign(q, back), rtol=0, atol=1e-14)
    assert np.all(back[:, 0] >= 0)


def test_angle_matches_scipy_and_ignores_signs() -> None:
    p, q = random_quats(64, 7), random_quats(64, 8)
    ang = P.quat_angle(p, q)
    assert_allclose(ang, (rot(p).inv() * rot(q)).magnitude(), rtol=0, atol=1e-12)
    assert_allclose(P.quat_angle(-p, q), ang, rtol=0, atol=1e-15)
    assert_allclose(P.quat_angle(p, -3.0 * q), ang, rtol=0, atol=1e-14)
    assert_allclose(P.quat_angle(p, p), 0.0, rtol=0, atol=1e-7)


def test_align_signs_and_make_continuous() -> None:
    q = random_quats(100, 9)
    ref = random_quats(1, 10)[0]
    a = P.align_signs(q, ref)
    assert np.all(a @ ref >= 0)
    assert_allclose(np.abs(a), np.abs(q))
    assert np.all((a == q).all(axis=1) | (a == -q).all(axis=1))
    assert_allclose(P.align_signs(q, q), q)  # row-wise references broadcast

    # a smooth path stored with random signs
    t = np.linspace(0, 1, 80)[:, None]
    path = wxyz(Rotation.from_rotvec(np.hstack([2 * t, np.sin(3 * t), -t])))
    flips = np.where(np.random.default_rng(11).random(80) < 0.3, -1.0, 1.0)
    c = P.make_continuous(flips[:, None] * path, ref=path[0])
    assert np.all(np.sum(c[1:] * c[:-1], axis=1) > 0)
    assert_allclose(
        c, path, rtol=0, atol=1e-15
    )  # started in path[0]'s hemisphere: the original signs
    assert P.make_continuous(np.zeros((0, 4))).shape == (0, 4)


def test_mean_quaternion_matches_scipy_and_is_sign_invariant() -> None:
    rng = np.random.default_rng(12)
    centre = Rotation.from_rotvec([0.4, -1.0, 2.0])
    cloud = centre * Rotation.from_rotvec(0.3 * rng.standard_normal((60, 3)))
    q = wxyz(cloud)
    m = P.mean_quaternion(q)
    assert m.shape == (4,)
    assert_allclose(np.linalg.norm(m), 1.0, rtol=0, atol=1e-15)
    assert m[0] >= 0
    assert P.quat_angle(m, wxyz(cloud.mean())) < 1e-10
    flips = np.where(rng.random(60) < 0.5, -1.0, 1.0)[:, None]
    assert_allclose(
        P.mean_quaternion(flips * q * rng.uniform(0.5, 2.0, (60, 1))), m, rtol=0, atol=1e-14
    )
    w = rng.uniform(0, 1, 60)
    assert P.quat_angle(P.mean_quaternion(q, w), wxyz(cloud.mean(weights=w))) < 1e-10
    one = np.zeros(60)
    one[7] = 1.0
    assert P.quat_angle(P.mean_quaternion(q, one), q[7]) < 1e-7


def test_mean_quaternion_rejects_no_unique_mean() -> None:
    q = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])  # identity and pi about x
    with pytest.raises(ValueError, match="not unique"):
        P.mean_quaternion(q)


def test_right_jacobian_first_order() -> None:
    rng = np.random.default_rng(13)
    v = np.concatenate(
        [rng.standard_normal((6, 3)), 1e-3 * rng.standard_normal((2, 3)), [[0.0] * 3]]
    )
    J = P.right_jacobian(v)
    assert J.shape == (9, 3, 3)
    assert_allclose(J[-1], np.eye(3), rtol=0, atol=1e-15)
    h = 1e-6
    for i in range(len(v)):
        fd = np.empty((3, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            d = Rotation.from_rotvec(v[i]).inv() * Rotation.from_rotvec(v[i] + e)
            fd[:, k] = d.as_rotvec() / h
        assert_allclose(J[i], fd, rtol=0, atol=1e-5)


@pytest.mark.filterwarnings("error")  # no overflow warnings on the way
def test_huge_quaternions_normalise_and_small_ones_are_unchanged() -> None:
    # |q|^2 overflows from ~1.3e154: the norm is taken on a copy scaled by a power of two
    assert_allclose(P.quat_normalize([1e160, 0, 0, 0]), P.IDENTITY, rtol=0, atol=0)
    assert_allclose(P.quat_normalize([1.7e308, -1.7e308, 1.7e308, 1.7e308]), [0.5, -0.5, 0.5, 0.5])
    q = random_quats(64, 40)
    assert_allclose(P.quat_normalize(q * 1e200), q, rtol=0, atol=1e-15)
    assert_allclose(P.quat_log(q * 1e300), P.quat_log(q), rtol=0, atol=1e-14)
    assert_allclose(P.quat_angle(q * 1e250, q[::-1] * 1e-5), P.quat_angle(q, q[::-1]), atol=1e-12)
    # where |q|^2 is representable, exactly the same numbers as q / |q|
    raw = np.random.default_rng(41).standard_normal((1000, 4)) * np.logspace(-6, 150, 1000)[:, None]
    np.testing.assert_array_equal(
        P.quat_normalize(raw), raw / np.linalg.norm(raw, axis=1, keepdims=True)
    )
    # a zero quaternion stays an error, a huge one does not read as zero
    with pytest.raises(ValueError, match=r"zero-norm quaternion \(norm 0 <"):
        P.quat_normalize([0.0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"zero-norm quaternion \(norm 1e-300"):
        P.quat_normalize([1e-300, 0, 0, 0])
    # signs and means of huge quaternions (dot products scaled too)
    big = np.array([[-1e300, 1e300, 0.0, 0.0]])
    assert_allclose(P.align_signs(big, [1e300, 0, 0, 0]), -big, rtol=0, atol=0)
    seq = np.array([[1e300, 0.0, 0.0, 0.0], [-1e300, 1e300, 0.0, 0.0]])
    assert_allclose(P.make_continuous(seq), [seq[0], -seq[1]], rtol=0, atol=0)
    w = np.random.default_rng(42).uniform(0.1, 1.0, 64)
    assert_allclose(P.mean_quaternion(q, 1e308 * w), P.mean_quaternion(q, w), rtol=0, atol=1e-14)
    assert_allclose(P.mean_quaternion(q, 1e-300 * w), P.mean_quaternion(q, w), rtol=0, atol=1e-14)
    # a product that overflows is refused, not NaN
    with pytest.raises(ValueError, match="quaternion product overflows"):
        P.quat_multiply([1e200, 1e200, 0, 0], [1e200, -1e200, 0, 0])


@pytest.mark.filterwarnings("error")
def test_exp_of_large_rotation_vectors_is_a_unit_quaternion() -> None:
    # along the coordinate axes |v| is exactly theta (elsewhere it is rounded, and for large
    # theta an ulp of theta is many turns)
    theta = np.array([7.0, 1e3, 1e12, 1e100, 1e300, 1.5e308])
    axes = np.array(
        [[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0], [-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]
    )
    v = axes * theta[:, None]
    q = P.quat_exp(v)
    assert np.all(np.isfinite(q))
    assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=2e-16)  # 2e-5 off at 1e12 before
    # one half angle for both parts: exactly (cos(theta / 2), sin(theta / 2) u)
    assert_allclose(q[:, 0], np.cos(theta / 2), rtol=0, atol=1e-15)
    assert_allclose(q[:, 1:], np.sin(theta / 2)[:, None] * axes, rtol=0, atol=1e-15)
    rng = np.random.default_rng(43)
    w = rng.standard_normal((20, 3)) * rng.uniform(7.0, 1e3, (20, 1))
    q = P.quat_exp(w)
    assert_allclose(q, same_sign(wxyz(Rotation.from_rotvec(w)), q), rtol=0, atol=1e-12)
    assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=2e-16)
    # |v| itself past the largest double
    huge = P.quat_exp([1.7e308, 1.7e308, 1.7e308])
    assert_allclose(np.linalg.norm(huge), 1.0, rtol=0, atol=2e-16)
    assert_allclose(huge[1:], huge[1] * np.ones(3), rtol=0, atol=0)
    # continuous at one full turn, where the evaluation switches
    u = w[0] / np.linalg.norm(w[0])
    below, above = P.quat_exp(np.stack([(2 * np.pi - 1e-12) * u, (2 * np.pi + 1e-12) * u]))
    assert_allclose(below, above, rtol=0, atol=1e-12)
    pose = P.TangentChart(P.IDENTITY).from_tangent([0.0, 0.0, 0.0, 1e300, 0.0, 0.0])
    assert_allclose(np.linalg.norm(pose[3:]), 1.0, rtol=0, atol=2e-16)
    # the right Jacobian too: finite, the same matrix on either side of one turn
    J = P.right_jacobian(np.concatenate([v, [[1.7e308] * 3]]))
    assert np.all(np.isfinite(J))
    Jb, Ja = P.right_jacobian(np.stack([(2 * np.pi - 1e-9) * u, (2 * np.pi + 1e-9) * u]))
    assert_allclose(Jb, Ja, rtol=0, atol=1e-8)
    # for t -> inf: I + [u]x^2 (the projector onto the axis)
    assert_allclose(J[4], np.outer(axes[4], axes[4]), rtol=0, atol=1e-12)
    assert_allclose(J[-1], np.full((3, 3), 1.0 / 3.0), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- tangent chart
def test_chart_matches_scipy() -> None:
    q0 = random_quats(1, 14)[0]
    chart = P.TangentChart(3.0 * q0)
    assert_allclose(np.linalg.norm(chart.q0), 1.0, rtol=0, atol=1e-15)
    near = rot(q0) * Rotation.from_rotvec(0.8 * np.random.default_rng(15).standard_normal((30, 3)))
    q = wxyz(near) * np.where(np.arange(30) % 3 == 0, -1.0, 1.0)[:, None]
    v = chart.log(q)
    assert_allclose(v, (rot(chart.q0).inv() * rot(q)).as_rotvec(), rtol=0, atol=1e-12)
    assert_allclose(chart.angle(q), np.linalg.norm(v, axis=1), rtol=0, atol=1e-12)
    back = chart.exp(v)
    assert_allclose(back, same_sign(q, back), rtol=0, atol=1e-14)
    assert np.all(back @ chart.q0 >= 0)  # in q0's hemisphere
    poses = np.hstack([np.random.default_rng(16).standard_normal((30, 3)), q])
    x = chart.to_tangent(poses)
    assert_allclose(x, np.hstack([poses[:, :3], v]), rtol=0, atol=1e-15)
    y = chart.from_tangent(x)
    assert_allclose(y[:, :3], poses[:, :3])
    assert_allclose(y[:, 3:], same_sign(q, y[:, 3:]), rtol=0, atol=1e-14)


def test_chart_check_rejects_orientations_near_pi() -> None:
    chart = P.TangentChart(P.IDENTITY)
    ok = P.quat_exp(np.array([[0.0, 0.0, 0.89 * np.pi], [0.1, 0.0, 0.0]]))
    chart.check(ok)
    far = P.quat_exp(np.array([[0.1, 0.0, 0.0], [0.0, 0.0, 0.95 * np.pi]]))
    with pytest.raises(ValueError, match=r"poses\[3\] has an orientation at index \(1,\) 171.0"):
        chart.check(far, "poses[3]")


def test_local_covariance_matches_finite_differences() -> None:
    rng = np.random.default_rng(17)
    chart = P.TangentChart(random_quats(1, 18)[0])
    x = np.hstack([rng.standard_normal((4, 3)), 0.7 * rng.standard_normal((4, 3))])
    A = rng.standard_normal((4, 6, 6))
    C = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    local = chart.local_covariance(x, C)
    h = 1e-6
    for i in range(4):
        # delta(d) = log(q(x)^-1 q(x + d)) for a chart step d in the rotation part
        Jfd = np.eye(6)
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            d = Rotation.from_rotvec(x[i, 3:]).inv() * Rotation.from_rotvec(x[i, 3:] + e)
            Jfd[3:, 3 + k] = d.as_rotvec() / h
        assert_allclose(local[i], Jfd @ C[i] @ Jfd.T, rtol=1e-4, atol=1e-6)
    x0 = x.copy()
    x0[:, 3:] = 0.0
    assert_allclose(chart.local_covariance(x0, C), C, rtol=0, atol=1e-14)


def test_canonicalize_pose_inputs() -> None:
    rng = np.random.default_rng(19)
    s = np.hstack([rng.standard_normal((20, 3)), random_quats(20, 20)])
    ref = random_quats(1, 21)[0]
    c = P.canonicalize_pose_inputs(s, ref)
    flipped = s.copy()
    flipped[:, 3:] *= -2.5
    assert_allclose(P.canonicalize_pose_inputs(flipped, ref), c, rtol=0, atol=1e-15)
    assert np.all(c[:, 3:] @ ref >= 0)
    assert_allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0, rtol=0, atol=1e-15)
    assert_allclose(c[:, :3], s[:, :3])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: P.quat_normalize(np.zeros(4)), "zero-norm quaternion"),
        (lambda: P.quat_normalize(np.array([[1.0, 0, 0, 0], [0, 0, 1e-9, 0]])), r"index \(1,\)"),
        (lambda: P.quat_normalize([1.0, np.nan, 0, 0]), "NaN or inf"),
        (lambda: P.quat_log([1.0, 0.0, 0.0]), r"shape \(\.\.\., 4\)"),
        (lambda: P.quat_exp(np.ones((2, 4))), r"shape \(\.\.\., 3\)"),
        (lambda: P.quat_multiply([1.0, 0, 0, 0], "abc"), "numeric"),
        (lambda: P.mean_quaternion(np.zeros((0, 4))), "empty"),
        (lambda: P.mean_quaternion([1.0, 0, 0, 0]), r"shape \(n, 4\)"),
        (lambda: P.mean_quaternion(np.eye(4)[:2], [1.0, -1.0]), "non-negative"),
        (lambda: P.mean_quaternion(np.eye(4)[:2], [1.0]), "1 entries for 2"),
        (lambda: P.make_continuous([1.0, 0, 0, 0]), r"sequence of shape \(T, 4\)"),
        (lambda: P.TangentChart(np.zeros(4)), "q0 has a zero-norm"),
        (lambda: P.TangentChart(np.eye(4)), r"q0 must have shape \(4,\)"),
        (lambda: P.TangentChart(P.IDENTITY).to_tangent(np.ones((3, 6))), r"shape \(\.\.\., 7\)"),
        (
            lambda: P.TangentChart(P.IDENTITY).local_covariance(np.zeros((2, 6)), np.eye(6)),
            r"cov must have shape \(2, 6, 6\)",
        ),
        (lambda: P.canonicalize_pose_inputs(np.zeros(7), P.IDENTITY), "s \\(quaternion part\\)"),
    ],
)
def test_utilities_reject_bad_input(call: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


# --------------------------------------------------------------------------- PoseKMP
BASE = Rotation.from_rotvec([2.5, 0.5, -0.3])  # far from the identity: q0 must matter


def time_demos(seed: int = 30, T: int = 60) -> tuple[list[np.ndarray], list[np.ndarray]]:
    poses = smooth_pose_demos(3, T, seed, BASE)
    times = [np.linspace(0.0, 4.0, T) for _ in poses]
    return times, poses


def pose_input_demos(seed: int = 31, T: int = 60) -> tuple[list[np.ndarray], list[np.ndarray]]:
    inputs = smooth_pose_demos(3, T, seed, Rotation.from_rotvec([0.0, 3.0, 0.0]), spread=0.8)
    poses = smooth_pose_demos(3, T, seed + 1, BASE)
    return inputs, poses


def fit(kind: str, model: str, **kw: Any) -> tuple[P.PoseKMP, list[np.ndarray], list[np.ndarray]]:
    S, X = time_demos() if kind == "time" else pose_input_demos()
    kh = 1.0 if kind == "time" else 4.0
    args: dict[str, Any] = {"n_points": 30, "n_components": 4, "kh": kh, **kw}
    if model == "mixture":
        args.setdefault("n_models", 3)
    return P.PoseKMP.from_demos(S, X, model=model, **args), S, X  # type: ignore[arg-type]


def tangent_by_scipy(q0: np.ndarray, poses: np.ndarray) -> np.ndarray:
    return np.hstack([poses[..., :3], (rot(q0).inv() * rot(poses[..., 3:])).as_rotvec()])


def canonical_by_hand(s: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    q = s[:, 3:] / np.linalg.norm(s[:, 3:], axis=1, keepdims=True)
    return np.hstack([s[:, :3], same_sign(q, q_ref)])


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("kind", ["time", "pose"])
def test_pose_kmp_equals_direct_solve_in_tangent_space(kind: str, model: str) -> None:
    rng = np.random.default_rng(32)
    pm, S, X = fit(kind, model, lambda_mean=0.5, lambda_cov=2.0, alpha=0.7)
    expected_model = {"instant": ikmp.InstantKMP, "batch": ikmp.KMP, "mixture": ikmp.MixtureKMP}
    assert type(pm.model) is expected_model[model]
    assert pm.input_dim == (1 if kind == "time" else 7)
    assert pm.pose_input is (kind == "pose")

    # the chart: the mean orientation of the demos (scipy), each demo's tangent coordinates
    all_rot = rot(np.concatenate([x[:, 3:] for x in X]))
    assert P.quat_angle(pm.q0, wxyz(all_rot.mean())) < 1e-10
    outs = [tangent_by_scipy(pm.q0, x) for x in X]
    for x, o in zip(X, outs, strict=True):
        assert_allclose(pm.chart.to_tangent(x), o, rtol=0, atol=1e-12)
    if kind == "pose":
        assert pm.input_q_ref is not None
        qi = rot(np.concatenate([s[:, 3:] for s in S]))
        assert P.quat_angle(pm.input_q_ref, wxyz(qi.mean())) < 1e-10
        S = [canonical_by_hand(s, pm.input_q_ref) for s in S]
        grid = np.linspace(0, 1, 30)
        s_query = np.mean(
            [np.stack([np.interp(grid, np.linspace(0, 1, len(s)), c) for c in s.T], 1) for s in S],
            0,
        )
        s_query[:, 3:] /= np.linalg.norm(s_query[:, 3:], axis=1, keepdims=True)
    else:
        s_query = None
    ref = ikmp.ReferenceTrajectory.from_demos(S, outs, 30, 4, 0, s_query=s_query)
    assert_allclose(pm.reference.s, ref.s, rtol=0, atol=1e-12)
    assert_allclose(pm.reference.mu, ref.mu, rtol=0, atol=1e-8)
    assert_allclose(pm.reference.sigma, ref.sigma, rtol=0, atol=1e-10)

    # desired poses: given with either quaternion sign and a non-unit norm
    ref = pm.reference
    s_ref = ref.s
    if kind == "time":
        s_bars = [s_ref[0], np.array([1.37]), np.array([5.0])]  # replace, append, beyond the end
    else:
        off = np.zeros(7)
        off[:3] = [0.15, -0.1, 0.05]
        s_bars = [s_ref[0], s_ref[11] + off, s_ref[25] - off]
    targets = [
        np.concatenate([[0.1, 0.2, 0.3], wxyz(BASE * Rotation.from_rotvec(r))])
        for r in ([0.2, -0.1, 0.4], [-0.5, 0.3, 0.1], [0.0, 0.6, -0.2])
    ]
    A = rng.standard_normal((6, 6))
    sigmas = [1e-4 * np.eye(6), 1e-3 * (A @ A.T / 6 + np.eye(6)), 2e-4 * np.eye(6)]
    if model == "mixture":
        segs = np.array_split(np.arange(ref.n_points), 3)
        zeta = half_min_spacing(ref.s)
        direct = [Eq5Model(ref.s[g], ref.mu[g], ref.sigma[g], zeta) for g in segs]
    else:
        direct = [Eq5Model(ref.s, ref.mu, ref.sigma)]
    p = Params(kh=pm.model.get_params()["kh"], lambda_mean=0.5, lambda_cov=2.0, alpha=0.7)
    queries = np.concatenate([s_ref[::4], np.stack(s_bars)])
    if kind == "pose":  # queries with flipped, non-unit input quaternions
        queries[::2, 3:] *= -1.7

    def check() -> None:
        mean, cov = pm.predict(queries)
        Sq = queries if kind == "time" else canonical_by_hand(queries, pm.input_q_ref)
        preds = [direct_predict(*m.active(), Sq, p) for m in direct]
        if model == "mixture":
            m_d, c_d = gaussian_product([x[0] for x in preds], [x[1] for x in preds])
        else:
            m_d, c_d = preds[0]
        # measured here: ~5e-12 (mean), ~1e-12 (covariance)
        assert_allclose(mean[:, :3], m_d[:, :3], rtol=0, atol=1e-10)
        q_d = wxyz(rot(pm.q0) * Rotation.from_rotvec(m_d[:, 3:]))
        assert_allclose(mean[:, 3:], same_sign(q_d, mean[:, 3:]), rtol=0, atol=1e-10)
        assert_allclose(np.linalg.norm(mean[:, 3:], axis=1), 1.0, rtol=0, atol=1e-14)
        assert_allclose(cov, c_d, rtol=0, atol=1e-10 * max(1.0, np.abs(c_d).max()))
        assert_allclose(pm.predict_mean(queries), mean, rtol=0, atol=1e-12)

    check()
    ids = []
    for i, (s_bar, target, sig) in enumerate(zip(s_bars, targets, sigmas, strict=True)):
        given = target.copy()
        given[3:] *= -2.0 if i % 2 == 0 else 0.5
        if kind == "pose":
            s_in = s_bar.copy()
            s_in[3:] *= -3.0 if i == 1 else 1.0  # an input quaternion with the other sign
        else:
            s_in = float(s_bar[0])
        ids.append(pm.add_via_point(s_in, given, sig))
        s_can = s_bar if kind == "time" else canonical_by_hand(s_bar[None], pm.input_q_ref)[0]
        for m in direct:
            m.add(ids[-1], s_can, tangent_by_scipy(pm.q0, target), sig)
    check()
    vp = pm.via_points
    assert list(vp) == ids
    assert_allclose(
        vp[ids[1]].pose[3:], same_sign(targets[1][3:], vp[ids[1]].pose[3:]), rtol=0, atol=1e-14
    )
    assert_allclose(vp[ids[1]].sigma, sigmas[1])

    moved = np.concatenate([[0.0, -0.2, 0.5], wxyz(BASE * Rotation.from_rotvec([0.3, 0.3, 0.3]))])
    pm.move_via_point(ids[1], flip(moved))
    for m in direct:
        m.move(ids[1], tangent_by_scipy(pm.q0, moved))
    check()
    pm.remove_via_point(ids[0])
    for m in direct:
        m.remove(ids[0])
    check()


@pytest.mark.parametrize("kind", ["time", "pose"])
def test_move_is_a_drag_and_remove_restores(kind: str) -> None:
    pm, S, _ = fit(kind, "instant")
    s_bar = 2.1 if kind == "time" else S[0][20]
    q = pm.reference.s[::3]
    before_mean, before_cov = pm.predict(q)
    a = np.concatenate([[0.05, 0.1, 0.0], wxyz(BASE * Rotation.from_rotvec([0.1, 0.2, 0.0]))])
    b = np.concatenate([[0.15, 0.0, 0.1], wxyz(BASE * Rotation.from_rotvec([-0.2, 0.1, 0.3]))])
    vid = pm.add_via_point(s_bar, a, 1e-6)
    pm.move_via_point(vid, flip(b))  # a drag, given with the other quaternion sign
    fresh, _, _ = fit(kind, "instant")
    fresh.add_via_point(s_bar, b, 1e-6)
    m1, c1 = pm.predict(q)
    m2, c2 = fresh.predict(q)
    assert_allclose(m1, m2, rtol=0, atol=1e-9)
    assert_allclose(c1, c2, rtol=0, atol=1e-10)
    pm.remove_via_point(vid)
    m3, c3 = pm.predict(q)
    assert_allclose(m3, before_mean, rtol=0, atol=1e-9)
    assert_allclose(c3, before_cov, rtol=0, atol=1e-10)
    assert pm.via_points == {}


def test_non_unit_demo_quaternions_are_normalised() -> None:
    S, X = time_demos()
    rng = np.random.default_rng(33)
    scaled = [np.hstack([x[:, :3], x[:, 3:] * rng.uniform(0.3, 3.0, (len(x), 1))]) for x in X]
    a = P.PoseKMP.from_demos(S, X, n_points=30, n_components=4, kh=1.0)
    b = P.PoseKMP.from_demos(S, scaled, n_points=30, n_components=4, kh=1.0)
    t = np.linspace(-1, 5, 25)
    assert_allclose(b.predict_mean(t), a.predict_mean(t), rtol=0, atol=1e-12)


def test_covariance_is_a_sensible_6x6() -> None:
    pm, _, _ = fit("time", "instant", alpha=1.0)
    target = np.concatenate([[0.1, 0.1, 0.1], wxyz(BASE * Rotation.from_rotvec([0.5, 0.0, 0.0]))])
    pm.add_via_point(2.0, target, 1e-9)
    t = np.concatenate([np.linspace(0, 4, 41), [2.0, 30.0]])
    mean, cov = pm.predict(t)
    assert cov.shape == (43, 6, 6)
    assert_allclose(cov, np.swapaxes(cov, 1, 2), rtol=0, atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > -1e-12
    assert np.trace(cov[-2]) < 1e-6  # at the via-point: as certain as sigma_bar
    assert_allclose(cov[-1], np.eye(6), rtol=0, atol=1e-6)  # far from everything: the prior alpha I
    local_mean, local = pm.predict(t, frame="local")
    assert_allclose(local_mean, mean)
    assert_allclose(
        local, pm.chart.local_covariance(pm.chart.to_tangent(mean), cov), rtol=0, atol=1e-14
    )
    assert np.trace(local[-2]) < 1e-6


def test_pose_kmp_properties_and_clone() -> None:
    pm, S, X = fit("pose", "instant")
    s, poses, sig = pm.reference_poses()
    assert s.shape == (30, 7) and poses.shape == (30, 7) and sig.shape == (30, 6, 6)
    assert_allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0, rtol=0, atol=1e-14)
    c = pm.canonical_inputs(S[1][:5])  # demo 1 is stored as -q
    assert_allclose(c, canonical_by_hand(S[1][:5], pm.input_q_ref), rtol=0, atol=1e-15)
    vid = pm.add_via_point(S[0][10], X[0][10])
    other = pm.clone(kh=2.0)
    assert other.model.kh == 2.0 and list(other.via_points) == [vid]
    assert "InstantKMP" in repr(pm) and "pose_input=True" in repr(pm)


# --------------------------------------------------------------------------- bad input
def _with(seq: list[np.ndarray], i: int, value: np.ndarray) -> list[np.ndarray]:
    out = [x.copy() for x in seq]
    out[i] = value
    return out


def bad_demo_cases() -> list[Any]:
    S, X = time_demos(T=20)
    Si, Xi = pose_input_demos(T=20)
    nan = X[1].copy()
    nan[3, 4] = np.nan
    zero = X[0].copy()
    zero[5, 3:] = 0.0
    wide = X[2].copy()
    wide[:, 3:] = wxyz(Rotation.from_rotvec(np.outer(np.linspace(0, 1, 20), [0, 0, 6.0])))
    zero_in = Si[0].copy()
    zero_in[2, 3:] = 0.0
    kw = {"n_points": 10, "n_components": 2, "kh": 1.0}
    return [
        pytest.param(S, _with(X, 1, nan), kw, r"poses\[1\] contains NaN", id="nan"),
        pytest.param(
            S, _with(X, 0, X[0][:, :6]), kw, r"poses\[0\] must have shape \(T, 7\)", id="pose-shape"
        ),
        pytest.param(
            S,
            _with(X, 0, zero),
            kw,
            r"poses\[0\] \(quaternion part\) has a zero-norm",
            id="zero-quat",
        ),
        pytest.param(
            S, _with(X, 2, wide), kw, r"poses\[2\] has an orientation .* degrees", id="too-wide"
        ),
        pytest.param(_with(S, 1, Si[1]), X, kw, "demo 1 has input dimension 7", id="input-dims"),
        pytest.param(S, X[:2], kw, "got 3 and 2", id="counts"),
        pytest.param([], [], kw, r"\(>= 1\)", id="empty"),
        pytest.param(S, X, {**kw, "model": "gp"}, "model must be 'instant'", id="model-name"),
        pytest.param(S, X, {**kw, "pose_input": True}, "pose_input=True needs 7-D", id="pose-in"),
        pytest.param(S, X, {**kw, "kh": 0.0}, "kh must be", id="kh"),
        pytest.param(Si, Xi, {**kw, "n_points": 1}, "n_points must be", id="n_points"),
        pytest.param(
            _with(Si, 0, zero_in),
            Xi,
            kw,
            r"inputs\[0\] \(quaternion part\) has a zero",
            id="zero-input-quat",
        ),
        pytest.param(
            _with(S, 0, S[0][:5]), X, kw, "inputs have 5 samples but outputs 20", id="lengths"
        ),
    ]


@pytest.mark.parametrize(("S", "X", "kw", "match"), bad_demo_cases())
def test_from_demos_rejects_bad_demos(S: Any, X: Any, kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        P.PoseKMP.from_demos(S, X, **kw)


def test_via_points_and_queries_reject_bad_input_and_leave_the_model_as_it_was() -> None:
    pm_t, _, _ = fit("time", "instant")
    pm_p, Si, Xi = fit("pose", "mixture")
    good = Xi[0][10].copy()
    vid_t = pm_t.add_via_point(1.0, good)
    vid_p = pm_p.add_via_point(Si[0][10], good)
    far = np.concatenate([good[:3], wxyz(rot(pm_t.q0) * Rotation.from_rotvec([0, 0, 3.0]))])
    nan = good.copy()
    nan[1] = np.nan
    zero_s = Si[0][3].copy()
    zero_s[3:] = 0
    cases: list[tuple[Any, str]] = [
        (lambda: pm_t.add_via_point(1.0, good[:6]), r"pose_bar must have shape \(\.\.\., 7\)"),
        (
            lambda: pm_t.add_via_point(1.0, np.stack([good, good])),
            r"pose_bar must have shape \(7,\)",
        ),
        (lambda: pm_t.add_via_point(1.0, nan), "pose_bar contains NaN"),
        (lambda: pm_t.add_via_point(np.nan, good), "s_bar contains NaN"),
        (lambda: pm_t.add_via_point([1.0, 2.0], good), "single input"),
        (lambda: pm_t.add_via_point(1.0, good, np.eye(7)), r"sigma_bar must have shape \(6, 6\)"),
        (lambda: pm_t.add_via_point(1.0, good, -np.eye(6)), "not positive definite"),
        (lambda: pm_t.add_via_point(1.0, good, 0.0), "sigma_bar must be a finite number > 0"),
        (lambda: pm_t.add_via_point(1.0, far), "degrees from the chart's base"),
        (lambda: pm_t.move_via_point(vid_t, nan), "pose_bar contains NaN"),
        (lambda: pm_t.move_via_point(vid_t, far), "degrees from the chart's base"),
        (lambda: pm_t.move_via_point(99, good), "unknown via-point id 99"),
        (lambda: pm_t.remove_via_point(99), "unknown via-point id 99"),
        (lambda: pm_t.predict(np.ones((3, 2))), "input dimension 2, expected 1"),
        (lambda: pm_t.predict([1.0], frame="world"), "frame must be 'chart' or 'local'"),  # type: ignore[arg-type]
        (lambda: pm_p.add_via_point(Si[0][10][:6], good), "s_bar has 6 values"),
        (lambda: pm_p.add_via_point(zero_s, good), r"s_bar \(quaternion part\) has a zero-norm"),
        (lambda: pm_p.add_via_point(Si[0][10], good, np.ones((6, 6))), "not positive definite"),
        (lambda: pm_p.move_via_point(vid_p, good[:3]), r"shape \(\.\.\., 7\)"),
        (lambda: pm_p.predict(Si[0][:4, :6]), "input dimension 6, expected 7"),
        (lambda: pm_p.predict(zero_s), "zero-norm"),
    ]
    t = np.linspace(0, 4, 9)
    before_t = pm_t.predict(t)
    before_p = pm_p.predict(Si[1][::7])
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
    for a, b in zip(pm_t.predict(t), before_t, strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-12)
    for a, b in zip(pm_p.predict(Si[1][::7]), before_p, strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-12)
    assert list(pm_t.via_points) == [vid_t] and list(pm_p.via_points) == [vid_p]


@pytest.mark.filterwarnings("error")
def test_pose_inputs_with_huge_quaternions_are_normalised() -> None:
    td = transport(n_samples=100)
    L = P.PoseKMP.from_demos(td.left.inputs, td.left.outputs, n_points=40, kh=10.0)
    s = td.left.inputs[0][50].copy()
    huge = s.copy()
    huge[3:] *= 1e160  # |q|^2 overflows: the quaternion used to read as zero
    c = L.canonical_inputs(huge)
    assert_allclose(np.linalg.norm(c[0, 3:]), 1.0, rtol=0, atol=1e-15)
    assert_allclose(c, L.canonical_inputs(s), rtol=0, atol=1e-15)
    twin = L.clone()
    pose = td.left.outputs[0][50]
    assert L.add_via_point(huge, pose) == twin.add_via_point(s, pose) == 0
    q = td.left.inputs[1][::9]
    for a, b in zip(L.predict(q), twin.predict(q), strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-12)


def test_constructor_rejects_bad_models() -> None:
    s = np.linspace(0, 1, 10)
    ref3 = ikmp.ReferenceTrajectory(s, np.zeros((10, 3)), np.tile(np.eye(3), (10, 1, 1)))
    ref6 = ikmp.ReferenceTrajectory(s, np.zeros((10, 6)), np.tile(np.eye(6), (10, 1, 1)))
    chart = P.TangentChart(P.IDENTITY)
    with pytest.raises(ValueError, match="6-D outputs"):
        P.PoseKMP(ikmp.KMP(ref3, kh=1.0), chart)
    with pytest.raises(ValueError, match="must be a KMP, InstantKMP or MixtureKMP"):
        P.PoseKMP("model", chart)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="chart must be a TangentChart"):
        P.PoseKMP(ikmp.KMP(ref6, kh=1.0), P.IDENTITY)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="input dimension 7, got 1"):
        P.PoseKMP(ikmp.KMP(ref6, kh=1.0), chart, input_q_ref=P.IDENTITY)


# --------------------------------------------------------------------------- the dual-arm task
@pytest.fixture(scope="module")
def demos() -> tuple[Any, Any]:
    return transport(random_state=0), transport(random_state=0, sign_flips=False)


def test_transport_demos_really_have_sign_flips(demos: tuple[Any, Any]) -> None:
    flipped, clean = demos
    for a, b in zip(flipped.right.outputs, clean.right.outputs, strict=True):
        assert_allclose(np.abs(a), np.abs(b), rtol=0, atol=0)  # the same data up to signs
    dots = [np.sum(x[1:, 3:] * x[:-1, 3:], axis=1).min() for x in flipped.right.outputs]
    assert min(dots) < 0  # a sign switch within a demo
    firsts = [np.sign(x[0, 3:] @ flipped.right.outputs[0][0, 3:]) for x in flipped.right.outputs]
    assert -1.0 in firsts  # a demo stored entirely as -q


@pytest.mark.parametrize("model", MODELS)
def test_transport_end_to_end(demos: tuple[Any, Any], model: str) -> None:
    """Fit both arms, add start / pick / place of the undemonstrated basket, predict the chain."""
    flipped, clean = demos
    dual = P.DualArmPoseKMP.from_transport(flipped, model=model)
    dual_clean = P.DualArmPoseKMP.from_transport(clean, model=model)
    assert dual.right.input_dim == 1 and dual.left.pose_input
    points = P.transport_desired_points(flipped, "bottom")
    assert list(points) == ["start", "pick", "place"]
    assert [v[0] for v in points.values()] == [0.0, flipped.times["pick"], flipped.times["place"]]
    assert_allclose(points["start"][1], flipped.start["right"], rtol=0, atol=0)
    assert_allclose(points["pick"][1], flipped.bottom["pick"]["right"], rtol=0, atol=0)
    assert_allclose(points["place"][2], flipped.bottom["place"]["left"], rtol=0, atol=0)
    for t_ev, right_pose, left_pose in points.values():
        dual.add_via_point(t_ev, right_pose, left_pose)
        neg_r, neg_l = right_pose.copy(), left_pose.copy()
        neg_r[3:] *= -1.0
        neg_l[3:] *= -1.0
        dual_clean.add_via_point(t_ev, neg_r, neg_l)  # the other sign everywhere

    times = np.array([v[0] for v in points.values()])
    t = np.concatenate([np.linspace(0.0, 20.0, 41), times])
    pred = dual.predict(t)
    for arm in (pred.right, pred.left):
        assert arm.shape == (len(t), 7)
        assert_allclose(np.linalg.norm(arm[:, 3:], axis=1), 1.0, rtol=0, atol=1e-14)
    assert pred.right_cov.shape == pred.left_cov.shape == (len(t), 6, 6)

    # the desired points are passed (sigma_bar = 1e-9 I), the left arm through the chain
    ext_r, ext_l = extent(flipped.right.outputs), extent(flipped.left.outputs)
    for i, (_, right_pose, left_pose) in enumerate(points.values()):
        k = 41 + i
        assert np.linalg.norm(pred.right[k, :3] - right_pose[:3]) < 1e-3 * ext_r
        assert P.quat_angle(pred.right[k, 3:], right_pose[3:]) < 1e-3
        assert np.linalg.norm(pred.left[k, :3] - left_pose[:3]) < 1e-3 * ext_l
        assert P.quat_angle(pred.left[k, 3:], left_pose[3:]) < 1e-3

    # flipped demonstrations and via-points given as -q learn exactly the same
    other = dual_clean.predict(t)
    for a, b in zip(pred, other, strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-12)

    # the chain keeps the demonstrated coupling: the hands hold the 0.30 m basket while carrying
    mean_r, mean_l = dual.predict_mean(t)
    assert_allclose(mean_r, pred.right, rtol=0, atol=1e-12)
    assert_allclose(mean_l, pred.left, rtol=0, atol=1e-12)
    tt = np.linspace(7.5, 15.5, 161)
    mean_r, mean_l = dual.predict_mean(tt)
    gap = np.linalg.norm(mean_l[:, :3] - mean_r[:, :3], axis=1)
    assert np.all(np.abs(gap - 0.30) < 0.03), (gap.min(), gap.max())


def test_transport_instant_equals_batch(demos: tuple[Any, Any]) -> None:
    """The ill-conditioned case (7-D inputs with hold phases, sigma_bar = 1e-9 I): iKMP = KMP."""
    flipped, _ = demos
    points = P.transport_desired_points(flipped, "bottom")
    duals = [P.DualArmPoseKMP.from_transport(flipped, model=m) for m in ("instant", "batch")]
    for dual in duals:
        for t_ev, right_pose, left_pose in points.values():
            dual.add_via_point(t_ev, right_pose, left_pose)
    t = np.linspace(0.0, 20.0, 41)
    for a, b in zip(duals[0].predict(t), duals[1].predict(t), strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-8)  # measured: 2e-11 (poses), 1e-12 (covariances)


def test_dual_arm_move_and_remove(demos: tuple[Any, Any]) -> None:
    flipped, _ = demos
    kw: dict[str, Any] = {"model": "instant", "n_points": 60}
    points = P.transport_desired_points(flipped, "bottom")
    dual = P.DualArmPoseKMP.from_transport(flipped, **kw)
    ids = {k: dual.add_via_point(t, r, lp, 1e-6, 1e-6) for k, (t, r, lp) in points.items()}
    t_pick, r_pick, l_pick = points["pick"]
    r_new = r_pick.copy()
    r_new[:3] += [0.02, -0.01, 0.03]
    r_new[3:] = -wxyz(rot(r_pick[3:]) * Rotation.from_rotvec([0.0, 0.08, 0.0]))
    l_new = l_pick.copy()
    l_new[:3] += [0.0, 0.02, 0.03]
    dual.move_via_point(ids["pick"], right_pose=r_new)  # the left keeps its pose, at a new input
    dual.move_via_point(ids["pick"], left_pose=l_new)
    t_vp, r_vp, l_vp = dual.via_points[ids["pick"]]
    assert t_vp == t_pick
    assert P.quat_angle(r_vp[3:], r_new[3:]) < 1e-12 and P.quat_angle(l_vp[3:], l_new[3:]) < 1e-12

    fresh = P.DualArmPoseKMP.from_transport(flipped, **kw)
    for k, (t, r, lp) in points.items():
        if k == "pick":
            r, lp = r_new, l_new
        fresh.add_via_point(t, r, lp, 1e-6, 1e-6)
    t = np.linspace(0, 20, 41)
    for a, b in zip(dual.predict(t), fresh.predict(t), strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-8)

    nan = r_new.copy()
    nan[0] = np.nan
    before = dual.predict(t)
    with pytest.raises(ValueError, match="right_pose contains NaN"):
        dual.move_via_point(ids["place"], right_pose=nan)
    bad_left = l_new.copy()
    bad_left[3:] = 0.0
    with pytest.raises(ValueError, match="zero-norm"):
        dual.move_via_point(ids["place"], right_pose=r_new, left_pose=bad_left)
    with pytest.raises(ValueError, match="zero-norm"):
        dual.add_via_point(3.0, r_new, bad_left)
    with pytest.raises(ValueError, match="unknown via-point id 7"):
        dual.remove_via_point(7)
    for a, b in zip(dual.predict(t), before, strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-12)
    assert len(dual.right.via_points) == len(dual.left.via_points) == 3

    twin = dual.clone()
    for a, b in zip(twin.predict(t), dual.predict(t), strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-10)
    assert twin.via_points.keys() == dual.via_points.keys()
    smooth = dual.clone(right={"kh": 0.25}, left={"lambda_mean": 2.0})
    assert smooth.right.model.kh == 0.25 and smooth.left.model.lambda_mean == 2.0
    assert np.abs(smooth.predict_mean(t)[0] - twin.predict_mean(t)[0]).max() > 1e-3

    dual.remove_via_point(ids["pick"])
    fresh2 = P.DualArmPoseKMP.from_transport(flipped, **kw)
    for k, (tt, r, lp) in points.items():
        if k != "pick":
            fresh2.add_via_point(tt, r, lp, 1e-6, 1e-6)
    for a, b in zip(dual.predict(t), fresh2.predict(t), strict=True):
        assert_allclose(a, b, rtol=0, atol=1e-8)
    assert sorted(dual.via_points) == sorted([ids["start"], ids["place"]])


@pytest.mark.parametrize("model", ["instant", "mixture"])
def test_dual_arm_validates_both_arms_before_changing_either(
    demos: tuple[Any, Any], model: str
) -> None:
    flipped, _ = demos
    dual = P.DualArmPoseKMP.from_transport(flipped, n_points=60, model=model)
    points = P.transport_desired_points(flipped)
    vid = dual.add_via_point(*points["start"])
    t_pick, r, lp = points["pick"]
    zero_q = lp.copy()
    zero_q[3:] = 0.0
    far = r.copy()  # 180 degrees from both arms' orientations: neither chart holds it
    far[3:] = P.quat_multiply(r[3:], [0.0, 0.0, 0.0, 1.0])
    cases: list[tuple[Any, str]] = [
        # the audit's case: a bad sigma_left used to change the right arm first
        (lambda: dual.add_via_point(10.0, r, lp, None, -np.eye(6)), "sigma_left is not positive"),
        (lambda: dual.add_via_point(10.0, r, lp, None, np.ones((7, 7))), r"sigma_left must have"),
        (lambda: dual.add_via_point(10.0, r, lp, 0.0), "sigma_right must be a finite number > 0"),
        (lambda: dual.add_via_point(10.0, r, lp, "x"), "sigma_right must be a positive number"),
        (lambda: dual.add_via_point(np.nan, r, lp), "t contains NaN"),
        (lambda: dual.add_via_point(10.0, r, zero_q), r"left_pose \(quaternion part\) has a zero"),
        (lambda: dual.add_via_point(10.0, r, lp[:6]), r"left_pose must have shape \(\.\.\., 7\)"),
        (lambda: dual.add_via_point(10.0, far, lp), "right_pose has an orientation"),
        (lambda: dual.move_via_point(vid, r, zero_q), r"left_pose \(quaternion part\)"),
        (lambda: dual.move_via_point(vid, far), "right_pose has an orientation"),
        (lambda: dual.move_via_point(vid, left_pose=zero_q), r"left_pose \(quaternion part\)"),
        # booleans are no ids (True == 1 would be a real id here)
        (lambda: dual.remove_via_point(True), "unknown via-point id True"),
        (lambda: dual.move_via_point(np.False_, r), "unknown via-point id np.False_"),
    ]
    dual.add_via_point(t_pick, r, lp)  # id 1, so that True would find it
    t = np.linspace(0.0, 20.0, 21)
    before = dual.predict(t)
    counters = (dual._next_id, dual.right.model._next_id, dual.left.model._next_id)
    via = dual.via_points
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
    for a, b in zip(dual.predict(t), before, strict=True):
        np.testing.assert_array_equal(a, b)  # bit for bit: nothing was changed
    assert (dual._next_id, dual.right.model._next_id, dual.left.model._next_id) == counters
    assert dual.via_points.keys() == via.keys()

    # A numerical refusal of the left arm after both arms' arguments passed, before or after
    # the left arm changed itself: both arms come back bit for bit, with their id counters.
    def refusing(method: Any) -> Any:
        def call(*args: Any, **kw: Any) -> Any:
            method(*args, **kw)  # the change is made, then refused
            raise ValueError("K + lambda Sigma is numerically singular (test)")

        return call

    twin = P.DualArmPoseKMP.from_transport(flipped, n_points=60, model=model)
    twin.add_via_point(*points["start"])
    twin.add_via_point(t_pick, r, lp)
    twin.predict(t)  # the same queries as the model refused (kept query products, see ikmp.kmp)
    add = lambda: dual.add_via_point(*points["place"])  # noqa: E731
    move = lambda: dual.move_via_point(vid, right_pose=points["place"][1])  # noqa: E731
    remove = lambda: dual.remove_via_point(vid)  # noqa: E731
    # (the left arm's removal in a move comes after its addition of the new point)
    for name, call in (
        ("add_via_point", add),
        ("add_via_point", move),
        ("remove_via_point", move),
        ("remove_via_point", remove),
    ):
        original = getattr(dual.left, name)
        setattr(dual.left, name, refusing(original))
        with pytest.raises(ValueError, match="numerically singular"):
            call()
        setattr(dual.left, name, original)
        for a, b in zip(dual.predict(t), before, strict=True):
            np.testing.assert_array_equal(a, b)
        assert (dual._next_id, dual.right.model._next_id, dual.left.model._next_id) == counters
        assert dual.via_points.keys() == via.keys()
        assert len(dual.right.via_points) == len(dual.left.via_points) == 2
    # and later results are those of a twin that was never refused anything
    for d in (dual, twin):
        assert d.add_via_point(*points["place"]) == 2
        d.move_via_point(vid, right_pose=points["place"][1])
        d.remove_via_point(1)
    for a, b in zip(dual.predict(t), twin.predict(t), strict=True):
        np.testing.assert_array_equal(a, b)


def test_dual_arm_rejects_bad_setups(demos: tuple[Any, Any]) -> None:
    flipped, _ = demos
    right, _, _ = fit("time", "batch")
    left, _, _ = fit("pose", "batch")
    with pytest.raises(ValueError, match="time input"):
        P.DualArmPoseKMP(left, left)
    with pytest.raises(ValueError, match="pose_input"):
        P.DualArmPoseKMP(right, right)
    with pytest.raises(ValueError, match="must be PoseKMP"):
        P.DualArmPoseKMP(right, "left")  # type: ignore[arg-type]
    d = flipped.right
    with pytest.raises(ValueError, match="as many demonstrations"):
        P.DualArmPoseKMP.from_demos(d.inputs, d.outputs, d.outputs[:2])
    moved = [x.copy() for x in d.outputs]
    moved[2][50, 0] += 0.01
    fake = SimpleNamespace(right=d, left=SimpleNamespace(inputs=moved, outputs=d.outputs))
    with pytest.raises(ValueError, match="demo 2: the left arm's inputs are not the right arm's"):
        P.DualArmPoseKMP.from_transport(fake)
    with pytest.raises(ValueError, match="basket must be"):
        P.transport_desired_points(flipped, "middle")  # type: ignore[arg-type]


@pytest.mark.parametrize("model", ["instant", "mixture"])
def test_dual_arm_batch_equals_one_at_a_time(demos: tuple[Any, Any], model: str) -> None:
    """``add_via_points`` of both arms: the same model as the points one at a time; a refusal
    by either arm (the left arm's after the right arm took its points) changes nothing."""
    flipped, _ = demos
    one = P.DualArmPoseKMP.from_transport(flipped, n_points=60, model=model)
    batch = P.DualArmPoseKMP.from_transport(flipped, n_points=60, model=model)
    pts = P.transport_desired_points(flipped)
    ts = np.array([pts[k][0] for k in ("start", "pick", "place")])
    R = np.stack([pts[k][1] for k in ("start", "pick", "place")])
    L = np.stack([pts[k][2] for k in ("start", "pick", "place")])
    want = [one.add_via_point(t, r, lp) for t, r, lp in zip(ts, R, L, strict=True)]
    t = np.linspace(0.0, 20.0, 21)
    before = batch.predict(t)
    counters = (batch._next_id, batch.right.model._next_id, batch.left.model._next_id)
    zero_q = L.copy()
    zero_q[1, 3:] = 0.0
    for args, match in [
        ((ts, R, L[:2]), r"left_poses must have shape \(3, 7\)"),
        ((ts, R, zero_q), r"left_poses \(quaternion part\) has a zero"),
        ((ts, R, L, None, -np.eye(6)), "sigma_left is not positive"),
        ((ts, R, L, np.ones((3, 6, 6))), r"sigma_right\[0\] is not positive"),
        ((ts[:2], R, L), r"right_poses must have shape \(2, 7\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            batch.add_via_points(*args)
        for a, b in zip(batch.predict(t), before, strict=True):
            np.testing.assert_array_equal(a, b)
        assert (batch._next_id, batch.right.model._next_id, batch.left.model._next_id) == counters
        assert not batch.via_points
    assert batch.add_via_points(ts, R, L) == want
    for a, b in zip(batch.predict(t), one.predict(t), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    for d in (one, batch):
        d.move_via_point(want[1], left_pose=L[2])
    one.remove_via_point(want[0])
    one.remove_via_point(want[2])
    batch.remove_via_points([want[0], want[2]])
    for a, b in zip(batch.predict(t), one.predict(t), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    assert list(batch.via_points) == [want[1]]
    with pytest.raises(ValueError, match="unknown via-point id"):
        batch.remove_via_points([want[1], want[0]])
    assert list(batch.via_points) == [want[1]]


def test_a_right_pose_dragged_in_small_steps_ends_as_a_fresh_fit() -> None:
    """Two hundred 0.05 mm drags of a point's right pose (the left arm's input): the left arm
    ends as a fit with the final point. Its old point goes before the new one is placed
    (eq. 5); added first, each drag of under zeta stacked on the old slot, the reference point
    it replaced stayed replaced (0.87 mm off), and every small drag was a refit."""
    demos = transport(n_demos=5, n_samples=200, random_state=0)
    dm = P.DualArmPoseKMP.from_transport(demos, model="instant")
    S, Pl, _ = dm.left.reference_poses()
    r, left = S[40].copy(), Pl[40].copy()
    left[2] += 0.02
    vid = dm.add_via_point(8.0, r, left)
    refits = dm.left.model.n_refits
    for _ in range(200):
        r[0] += 5e-5
        dm.move_via_point(vid, r)
    fresh = P.DualArmPoseKMP.from_transport(demos, model="instant")
    fresh.add_via_point(8.0, r, left)
    assert dm.left.model.n_points == fresh.left.model.n_points
    t = np.linspace(0.0, 20.0, 41)
    a, b = dm.predict(t).left, fresh.predict(t).left
    assert_allclose(a[:, :3], b[:, :3], atol=1e-9)
    assert float(np.degrees(P.quat_angle(a[:, 3:], b[:, 3:])).max()) < 1e-7
    assert dm.left.model.n_refits - refits <= 2  # (the drift guard's, not one a drag)


@pytest.mark.parametrize("model", ["instant", "batch", "mixture"])
def test_a_constant_orientation_is_learned(model: str) -> None:
    """Demonstrations that keep one orientation (a very common task) left the chart's tangent
    coordinates at rounding noise: the reference's rotation variance came out near 1e-37 and
    iKMP and KMP refused to build (the mixture built a degenerate model)."""
    t = np.linspace(0.0, 4.0, 60)
    q = P.quat_normalize([0.3, 0.5, -0.2, 0.7])
    demos = [
        np.hstack(
            [np.stack([0.3 * np.sin(t + a), 0.2 * np.cos(t), 0.1 * t], 1), np.tile(q, (60, 1))]
        )
        for a in (0.0, 0.1, 0.2)
    ]
    m = P.PoseKMP.from_demos([t] * 3, demos, model=model, n_points=30, n_components=4, kh=1.0)
    assert np.sqrt(m.reference.sigma[:, 3:, 3:].diagonal(axis1=1, axis2=2)).min() > 1e-4
    pose = m.predict_mean(np.array([[1.0], [2.5]]))
    assert_allclose(np.abs(pose[:, 3:] @ q), 1.0, atol=1e-9)
    vid = m.add_via_point(2.0, np.concatenate([[0.1, 0.2, 0.2], q]))
    assert_allclose(m.predict_mean(np.array([[2.0]]))[0, :3], [0.1, 0.2, 0.2], atol=1e-4)
    m.remove_via_point(vid)


def _arms() -> tuple[Any, Any]:
    d = transport(n_demos=3, n_samples=100, random_state=0)
    return d, P.DualArmPoseKMP.from_transport(d, model="batch", n_points=40)


@pytest.mark.parametrize("n_points", [None, float("inf"), float("nan"), [40], 10**13, 1])
def test_pose_inputs_refuse_a_bad_n_points(n_points: Any) -> None:
    """With pose inputs, n_points went through int() and np.linspace before it was checked:
    TypeError, OverflowError, a message naming nothing, or a 72 TiB allocation."""
    d = transport(n_demos=3, n_samples=100, random_state=0)
    with pytest.raises(ValueError, match="n_points"):
        P.PoseKMP.from_demos(d.left.inputs, d.left.outputs, n_points=n_points, kh=10.0)


def test_pose_constructors_refuse_wrong_types() -> None:
    """Each of these raised TypeError or AttributeError."""
    d, dm = _arms()
    cases = [
        (lambda: P.PoseKMP.from_demos(None, d.right.outputs, kh=1.0), "inputs must be a list"),
        (
            lambda: P.PoseKMP.from_demos(
                d.right.inputs, d.right.outputs, model="batch", n_points=40, kh=1.0, n_models=3
            ),
            "unknown parameter.*n_models.*model='batch'",
        ),
        (
            lambda: P.DualArmPoseKMP.from_transport(
                d, model="batch", n_points=40, right_kw={"kh": 2.0}
            ),
            "right_kw may not set kh",
        ),
        (lambda: P.DualArmPoseKMP.from_transport(d, left_kw=5), "left_kw must be a dict"),
        (lambda: P.DualArmPoseKMP.from_transport(None), "demos must be a TransportDemos"),
        (lambda: P.transport_desired_points(None), "demos must be a TransportDemos"),
        (lambda: dm.clone(right=5), "right must be a dict"),
    ]
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
    gen = P.PoseKMP.from_demos(
        (x for x in d.right.inputs), iter(d.right.outputs), model="batch", n_points=40, kh=1.0
    )
    assert gen.model.ref.n_points == 40  # (iterables are taken, as elsewhere)


def test_pose_refusals_name_the_pose_arguments() -> None:
    """A too-large position was reported under the model's names mu_bar / mu_bars."""
    d, dm = _arms()
    t, r, left = P.transport_desired_points(d)["pick"]
    far = left.copy()
    far[0] = 1e200
    before = dm.left.predict_mean(np.array([r]))
    for call, name in (
        (lambda: dm.add_via_point(t, r, far), "left_pose"),
        (lambda: dm.right.add_via_point(t, far), "pose_bar"),
        (lambda: dm.add_via_points([t], r[None], far[None]), "left_poses"),
    ):
        with pytest.raises(ValueError, match=rf"^{name}\b.*at most") as exc:
            call()
        assert "mu_bar" not in str(exc.value)
    vid = dm.right.add_via_point(t, r)
    with pytest.raises(ValueError, match=r"^pose_bar\b"):
        dm.right.move_via_point(vid, far)
    assert_allclose(dm.left.predict_mean(np.array([r])), before, rtol=0, atol=0)
