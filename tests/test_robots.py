"""The robots package: Panda forward / inverse kinematics along paths, single- and dual-arm."""

from __future__ import annotations

import doctest
import re
import threading
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

pin = pytest.importorskip("pinocchio")
pytest.importorskip("example_robot_data")

import robots  # noqa: E402
from robots import DualArm, Panda, paths  # noqa: E402
from robots import bench as robots_bench  # noqa: E402
from robots._rotations import (  # noqa: E402
    DOWN_WXYZ,
    axis_angle_quat,
    matrix_to_quat,
    quat_angle,
    quat_multiply,
    quat_to_matrix,
)

POS_TOL = 5e-4  # m, the figure
ROT_TOL = np.deg2rad(0.1)  # rad


@pytest.fixture(scope="module")
def eight() -> np.ndarray:
    return paths.figure_eight(200)


@pytest.fixture(scope="module")
def full_panda():
    """The 9-dof Panda (fingers free) as example-robot-data loads it: an independent reference."""
    import example_robot_data

    return example_robot_data.load("panda")


def random_q(rng: np.random.Generator, n: int, margin: float = 0.2) -> np.ndarray:
    arm = Panda()
    return rng.uniform(arm.lower + margin, arm.upper - margin, size=(n, 7))


def pose_errors(pose: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.linalg.norm(pose[:, :3] - target[:, :3], axis=1),
        quat_angle(pose[:, 3:], target[:, 3:]),
    )


def transform(yaw: float, xyz: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(axis_angle_quat([0.0, 0.0, 1.0], yaw))
    T[:3, 3] = xyz
    return T


# ---------------------------------------------------------------- model and forward kinematics
def test_model_files_and_limits():
    arm = Panda()
    assert arm.model.nq == 7 and arm.nq == 7
    assert arm.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert arm.urdf_path.is_file() and arm.urdf_path.name == "panda.urdf"
    uris = re.findall(r'filename="package://([^"]+)"', arm.urdf_path.read_text())
    assert len(uris) > 10
    for uri in uris:  # every mesh resolves under mesh_root
        assert (arm.mesh_root / uri).is_file(), uri
    assert_allclose(arm.lower[[3, 5]], [-3.0718, -0.0175])
    assert_allclose(arm.upper[[3, 5]], [-0.0698, 3.7525])
    assert np.all(arm.lower <= arm.q_default) and np.all(arm.q_default <= arm.upper)


def test_fk_default_pose_tcp_points_down():
    arm = Panda()
    pose = arm.fk(arm.q_default)
    assert pose.shape == (7,)
    assert_allclose(pose[:3], [0.307, 0.0, 0.487], atol=1e-3)
    assert_allclose(np.linalg.norm(pose[3:]), 1.0, atol=1e-12)
    assert_allclose(quat_to_matrix(pose[3:]), np.diag([1.0, -1.0, -1.0]), atol=1e-3)
    assert quat_angle(pose[3:], DOWN_WXYZ) < 1e-3  # w x y z order: (0, 1, 0, 0)


@pytest.mark.parametrize("base", [None, transform(0.7, (0.1, -0.3, 0.2))])
def test_fk_matches_pinocchio_full_model(full_panda, base):
    rng = np.random.default_rng(0)
    arm = Panda(base)
    model, data = full_panda.model, full_panda.model.createData()
    fid = model.getFrameId("panda_hand_tcp")
    B = np.eye(4) if base is None else base
    Q = random_q(rng, 20, margin=0.0)
    poses = arm.fk(Q)
    assert poses.shape == (20, 7)
    for q, pose in zip(Q, poses, strict=True):
        q9 = np.concatenate([q, [0.02, 0.02]])
        pin.framesForwardKinematics(model, data, q9)
        M = B @ data.oMf[fid].homogeneous
        assert_allclose(pose[:3], M[:3, 3], atol=1e-12)
        assert_allclose(quat_to_matrix(pose[3:]), M[:3, :3], atol=1e-12)
        xyzw = pin.Quaternion(M[:3, :3]).coeffs()  # Pinocchio's order: x y z w
        wxyz = np.array([xyzw[3], *xyzw[:3]])
        assert_allclose(np.abs(wxyz @ pose[3:]), 1.0, atol=1e-12)
        assert_allclose(arm.fk(q), pose)


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(1)
    quat = rng.normal(size=(500, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    R = quat_to_matrix(quat)
    assert_allclose(
        np.einsum("tji,tjk->tik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    back = matrix_to_quat(R)
    assert np.all(back[:, 0] >= 0.0)
    assert_allclose(np.abs(np.sum(back * quat, axis=1)), 1.0, atol=1e-12)
    for q, M in zip(quat[:20], R[:20], strict=True):  # Pinocchio agrees (coeffs are x y z w)
        assert_allclose(pin.Quaternion(q[0], q[1], q[2], q[3]).matrix(), M, atol=1e-12)
    small = axis_angle_quat([0.3, -0.2, 0.9], 1e-9)
    assert_allclose(quat_angle(DOWN_WXYZ, quat_multiply(DOWN_WXYZ, small)), 1e-9, rtol=1e-6)
    assert_allclose(quat_angle(quat, -quat), 0.0, atol=1e-7)


def test_urdf_cfg_and_base_pose():
    arm = Panda(transform(np.pi / 2, (0.0, 0.3, 0.0)))
    cfg = arm.urdf_cfg(arm.q_default, finger=0.01)
    assert cfg.shape == (8,)
    assert_allclose(cfg, [*arm.q_default, 0.01])
    assert arm.urdf_cfg(np.zeros((5, 7))).shape == (5, 8)
    assert_allclose(arm.base_pose[:3], [0.0, 0.3, 0.0])
    assert_allclose(quat_to_matrix(arm.base_pose[3:]), arm.base[:3, :3], atol=1e-12)


# ---------------------------------------------------------------- inverse kinematics
def test_ik_figure_eight_accurate_and_smooth(eight):
    arm = Panda()
    res = arm.ik_path(eight)
    assert res.q.shape == (200, 7) and res.ok.shape == (200,) and res.all_ok
    assert res.position_error.max() <= POS_TOL and res.rotation_error.max() <= ROT_TOL
    # The reported pose and errors are those of the returned joints, independently recomputed.
    fk = arm.fk(res.q)
    assert_allclose(res.pose, fk, atol=1e-12)
    pe, re_ = pose_errors(fk, eight)
    assert_allclose(res.position_error, pe, atol=1e-12)
    assert_allclose(res.rotation_error, re_, atol=1e-9)
    assert np.abs(np.diff(res.q, axis=0)).max() < 0.2
    assert np.all(res.q >= arm.lower) and np.all(res.q <= arm.upper)
    assert res.iterations[1:].max() <= 3  # warm-started from the previous pose


def test_ik_reaches_poses_of_smooth_joint_paths():
    """Targets made by fk from smooth joint paths are reachable: ik finds them, accurately."""
    rng = np.random.default_rng(2)
    arm = Panda()
    for _ in range(3):
        qa, qb = random_q(rng, 2, margin=0.4)
        s = np.linspace(0.0, 1.0, 80)[:, None]
        target = arm.fk(qa + (qb - qa) * (3 * s**2 - 2 * s**3))
        res = arm.ik_path(target, q0=qa)
        assert res.all_ok, res.position_error.max()
        pe, re_ = pose_errors(arm.fk(res.q), target)
        assert pe.max() <= arm.tol_position * (1 + 1e-9) and re_.max() <= arm.tol_rotation
        assert np.abs(np.diff(res.q, axis=0)).max() < 0.2


def test_first_pose_restarts_escape_local_minima():
    """Single poses of random configurations: from the default posture alone, some are missed."""
    rng = np.random.default_rng(0)
    target = Panda().fk(random_q(rng, 60, margin=0.1))
    plain, restarted = Panda(restarts=0), Panda()
    missed = [not plain.ik_path(p[None]).ok[0] for p in target]
    assert sum(missed) > 0
    for p in target:
        res = restarted.ik_path(p[None], warm_start=False)
        assert res.ok[0], res.position_error
        assert np.all(res.q >= restarted.lower) and np.all(res.q <= restarted.upper)


def test_joint_limits_never_exceeded():
    """A tool spin of 300 deg exceeds joint 7: the arm stops at its limit and says so."""
    arm = Panda()
    n = 60
    spin = quat_multiply(DOWN_WXYZ, axis_angle_quat([0.0, 0.0, 1.0], np.linspace(0, 5.2, n)))
    target = np.hstack([np.tile([0.45, 0.0, 0.4], (n, 1)), spin])
    res = arm.ik_path(target)
    assert np.all(res.q >= arm.lower) and np.all(res.q <= arm.upper)
    assert res.ok[0] and not res.ok[-1]
    assert_array_equal(res.q[-20:, 6], arm.upper[6])  # joint 7 pinned at its limit
    assert res.rotation_error[-1] > np.deg2rad(1.0)  # the other joints cannot make up for it
    assert_allclose(res.rotation_error, pose_errors(arm.fk(res.q), target)[1], atol=1e-9)
    # Random far targets: limits still hold.
    rng = np.random.default_rng(3)
    wild = np.hstack([rng.uniform(-1.5, 1.5, (40, 3)), rng.normal(size=(40, 4))])
    res = arm.ik_path(wild, q0=arm.q_default)
    assert np.all(res.q >= arm.lower) and np.all(res.q <= arm.upper)
    assert np.all(np.isfinite(res.q))


def test_unreachable_poses_reported_with_nearest_solution():
    arm = Panda()
    target = paths.figure_eight(100)
    target[40:50, 0] = 1.3  # 1.3 m in front of the base: beyond the Panda's reach
    res = arm.ik_path(target)
    expected = np.ones(100, dtype=bool)
    expected[40:50] = False
    assert_array_equal(res.ok, expected)
    assert np.all(res.position_error[40:50] > 0.3)
    assert np.all(res.position_error[expected] <= arm.tol_position)
    assert np.all(res.pose[40:50, 0] > 0.75)  # stretched towards the target
    assert_allclose(res.pose, arm.fk(res.q), atol=1e-12)
    assert np.all(res.q >= arm.lower) and np.all(res.q <= arm.upper)
    single = Panda().ik_path([[2.0, 0.0, 0.5]])
    assert not single.ok[0] and single.position_error[0] > 1.0


def test_position_only_keeps_tool_down(eight):
    arm = Panda()
    res = arm.ik_path(eight[:, :3])
    assert res.all_ok
    assert quat_angle(res.pose[:, 3:], DOWN_WXYZ).max() <= arm.tol_rotation
    assert_allclose(res.pose[:, :3], eight[:, :3], atol=arm.tol_position)
    # position_only=True ignores the given quaternions: the same targets as (T, 3).
    assert_allclose(Panda().ik_path(eight, position_only=True).q, res.q)
    # Another fixed orientation, per call or per arm.
    tilted = quat_multiply(axis_angle_quat([0.0, 1.0, 0.0], 0.3), DOWN_WXYZ)
    a = Panda().ik_path(eight[:, :3], orientation=tilted)
    b = Panda(orientation=tilted).ik_path(eight[:, :3])
    assert a.all_ok and quat_angle(a.pose[:, 3:], tilted).max() <= arm.tol_rotation
    assert_allclose(a.q, b.q)


def test_quaternions_normalised_and_sign_free(eight):
    ref = Panda().ik_path(eight)
    scaled = eight.copy()
    scaled[:, 3:] *= np.linspace(0.2, 3.0, 200)[:, None]
    res = Panda().ik_path(scaled)
    assert_allclose(res.q, ref.q, atol=1e-12)
    flipped = eight.copy()
    flipped[::2, 3:] *= -1.0
    assert_allclose(Panda().ik_path(flipped).q, ref.q, atol=1e-12)


def test_base_frame_targets_in_world():
    """An arm on a moved base solves world targets as the origin arm solves base-frame targets."""
    B = transform(-0.6, (0.2, 0.4, 0.1))
    moved, origin = Panda(B), Panda()
    local = paths.figure_eight(120)
    oR = quat_to_matrix(local[:, 3:])
    world = np.hstack([local[:, :3] @ B[:3, :3].T + B[:3, 3], matrix_to_quat(B[:3, :3] @ oR)])
    a, b = moved.ik_path(world), origin.ik_path(local)
    assert a.all_ok and b.all_ok
    assert_allclose(a.q, b.q, atol=1e-6)
    assert_allclose(moved.fk(a.q)[:, :3], world[:, :3], atol=moved.tol_position)


# ---------------------------------------------------------------- warm starts and the cache
def test_resolve_after_drag_matches_cold_solve(eight):
    arm = Panda()
    first = arm.ik_path(eight)
    dragged = paths.bump(eight, 100, shift=(0.0, 0.0, 0.03))
    warm = arm.ik_path(dragged)
    cold = Panda().ik_path(dragged)
    assert warm.all_ok and cold.all_ok
    assert warm.position_error.max() <= POS_TOL and warm.rotation_error.max() <= ROT_TOL
    assert_allclose(warm.q, cold.q, atol=1e-2)
    assert_allclose(warm.pose[:, :3], cold.pose[:, :3], atol=2 * arm.tol_position)
    # Far from the drag the previous solutions stand as they were, at no cost.
    still = np.linalg.norm(dragged[:, :3] - eight[:, :3], axis=1) < 1e-9
    assert still.sum() > 100
    assert_array_equal(warm.q[still], first.q[still])
    assert np.all(warm.iterations[still] == 0)
    assert warm.iterations.sum() < cold.iterations.sum() / 3
    assert np.abs(np.diff(warm.q, axis=0)).max() < 0.2
    # The same path again: nothing to do, the same answer.
    again = arm.ik_path(dragged)
    assert_array_equal(again.q, warm.q) and again.iterations.sum() == 0


def test_many_drags_stay_smooth_and_accurate(eight):
    rng = np.random.default_rng(4)
    arm = Panda()
    arm.ik_path(eight)
    path = eight
    for _ in range(15):
        shift = rng.uniform(-0.04, 0.04, 3)
        path = paths.bump(path, int(rng.integers(0, 200)), shift=shift, width=10.0)
        res = arm.ik_path(path)
        assert res.all_ok
        assert np.abs(np.diff(res.q, axis=0)).max() < 0.2
    cold = Panda().ik_path(path)
    assert_allclose(res.q, cold.q, atol=0.1)  # no drift in the redundant direction


def test_cache_rules(eight):
    arm = Panda()
    arm.ik_path(eight)
    # warm_start=False, a given q0 or clear_cache(): solved from scratch, exactly as a new arm.
    fresh = Panda().ik_path(eight)
    assert_array_equal(arm.ik_path(eight, warm_start=False).q, fresh.q)
    assert_array_equal(arm.ik_path(eight, q0=arm.q_default).q, fresh.q)
    arm.clear_cache()
    assert arm.ik_path(eight).iterations.sum() == fresh.iterations.sum()
    # A path of another length does not use the cache.
    short = arm.ik_path(eight[:50])
    assert_array_equal(short.q, Panda().ik_path(eight[:50]).q)
    # A different start changes the first solution.
    q0 = arm.q_default + 0.3
    assert not np.allclose(arm.ik_path(eight, q0=q0).q[0], fresh.q[0], atol=1e-3)


def test_threads_share_an_arm(eight):
    arm = Panda()
    out: list[np.ndarray] = []

    def work() -> None:
        out.append(arm.ik_path(eight).q)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ref = Panda().ik_path(eight).q
    assert len(out) == 4
    for q in out:
        assert_array_equal(q, ref)


# ---------------------------------------------------------------- dual arm
def test_dual_arm_transport():
    rig = DualArm()
    assert_allclose(rig.right.base[:3, 3], [0.0, -0.3, 0.0])
    assert_allclose(rig.left.base[:3, 3], [0.0, 0.3, 0.0])
    assert_allclose(rig.right.base[:3, :3], np.eye(3))
    assert rig.arms == (rig.right, rig.left)
    basket = paths.transport(100)
    assert np.all((basket[:, 0] >= 0.45 - 1e-12) & (basket[:, 0] <= 0.6 + 1e-12))
    right, left = paths.grasp_poses(basket)
    assert_allclose(np.linalg.norm(left[:, :3] - right[:, :3], axis=1), 0.3)
    assert np.all(right[:, 1] < left[:, 1])
    res = rig.ik_path(right, left)
    assert res.all_ok and res.ok.all()
    for arm, r, target in ((rig.right, res.right, right), (rig.left, res.left, left)):
        assert r.q.shape == (100, 7)
        assert r.position_error.max() <= POS_TOL and r.rotation_error.max() <= ROT_TOL
        pe, re_ = pose_errors(arm.fk(r.q), target)  # world frame, independently
        assert pe.max() <= POS_TOL and re_.max() <= ROT_TOL
        assert np.abs(np.diff(r.q, axis=0)).max() < 0.2
        assert np.all(r.q >= arm.lower) and np.all(r.q <= arm.upper)
    fr, fl = rig.fk(res.right.q, res.left.q)
    assert_allclose(fr, res.right.pose, atol=1e-12)
    assert_allclose(fl, res.left.pose, atol=1e-12)
    # The basket moved: both arms re-solve from their caches and still hold it.
    moved_r, moved_l = paths.grasp_poses(paths.bump(basket, 50, shift=(0.03, 0.0, 0.0)))
    again = rig.ik_path(moved_r, moved_l)
    assert again.all_ok and again.right.iterations.sum() < res.right.iterations.sum()


def test_dual_arm_follows_the_datasets_transport_demos():
    """The demonstrations of ikmp.datasets (same scene convention): every pose reached, smoothly."""
    from ikmp.datasets import transport

    demos = transport(n_demos=2, n_samples=100, random_state=0)
    rig = DualArm()
    assert_allclose(rig.right.base[:3, 3], demos.right_base)
    assert_allclose(rig.left.base[:3, 3], demos.left_base)
    for right, left in zip(demos.right.outputs, demos.left.outputs, strict=True):
        res = rig.ik_path(right, left, warm_start=False)  # their quaternions flip sign: fine
        assert res.all_ok
        for r in (res.right, res.left):
            assert r.position_error.max() <= POS_TOL and r.rotation_error.max() <= ROT_TOL
            assert np.abs(np.diff(r.q, axis=0)).max() < 0.2


def test_dual_arm_overrides_and_position_only():
    rig = DualArm(right_base=transform(0.0, (0.0, -0.35, 0.0)), tol_position=1e-4)
    assert_allclose(rig.right.base[:3, 3], [0.0, -0.35, 0.0])
    assert_allclose(rig.left.base[:3, 3], [0.0, 0.3, 0.0])
    assert rig.left.tol_position == 1e-4
    right, left = paths.grasp_poses(paths.transport(40)[:, :3])
    res = rig.ik_path(right[:, :3], left[:, :3], position_only=True)
    assert res.all_ok
    assert quat_angle(res.left.pose[:, 3:], DOWN_WXYZ).max() <= rig.left.tol_rotation


# ---------------------------------------------------------------- bad input
GOOD = paths.figure_eight(10)


def _with(idx: tuple, value: float) -> np.ndarray:
    P = GOOD.copy()
    P[idx] = value
    return P


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"poses": _with((3, 1), np.nan)}, "NaN or inf"),
        ({"poses": _with((0, 5), np.inf)}, "NaN or inf"),
        ({"poses": GOOD[:, :6]}, "shape"),
        ({"poses": GOOD[0]}, "shape"),
        ({"poses": GOOD[None]}, "shape"),
        ({"poses": np.empty((0, 7))}, "shape"),
        ({"poses": np.hstack([GOOD[:, :3], np.zeros((10, 4))])}, "quaternion of norm"),
        ({"poses": GOOD, "q0": np.zeros(6)}, "q0 must have shape"),
        ({"poses": GOOD, "q0": [0, 0, 0, -1, 0, np.nan, 0]}, "q0 contains NaN"),
        ({"poses": GOOD, "q0": np.zeros(7)}, r"q0 outside the joint limits at joints \[4\]"),
        ({"poses": GOOD, "q0": [3.0, 0, 0, -1, 0, 1, 0]}, r"joints \[1\]"),
        ({"poses": GOOD[:, :3], "orientation": [0, 0, 0, 0]}, "orientation has a quaternion"),
        ({"poses": GOOD[:, :3], "orientation": [1, 0, 0]}, "orientation must have 4"),
        ({"poses": GOOD, "orientation": DOWN_WXYZ}, "only used with position_only"),
        ({"poses": {}}, "poses must be an array of real numbers, got dict"),
        ({"poses": GOOD + 0j}, "poses must hold real numbers, got dtype complex"),
        ({"poses": GOOD > 0}, "poses must hold real numbers, got dtype bool"),
        ({"poses": [[0.5, 0, 0.4, "a", 1, 0, 0]]}, "poses must hold real numbers"),
        ({"poses": [[0.5, 0, 0.4], [0.5, 0]]}, "poses must be a rectangular array"),
        ({"poses": GOOD, "q0": "abc"}, "q0 must be an array of real numbers"),
        ({"poses": GOOD, "position_only": "no"}, "position_only must be True or False"),
        ({"poses": GOOD, "warm_start": np.ones(3)}, "warm_start must be True or False"),
    ],
)
def test_ik_bad_input(kwargs, match):
    arm = Panda()
    with pytest.raises(ValueError, match=match):
        arm.ik_path(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"base": np.eye(3)}, "4x4"),
        ({"base": np.full((4, 4), np.nan)}, "NaN or inf"),
        ({"base": np.diag([1.0, 1.0, -1.0, 1.0])}, "not a rotation"),
        ({"base": 2 * np.eye(4)}, "not a rotation"),
        ({"orientation": [0.0, 0.0, 0.0, 0.0]}, "orientation has a quaternion"),
        ({"tol_position": 0.0}, "tol_position must be a finite number > 0"),
        ({"max_iter": 0}, "max_iter"),
        ({"restarts": -1}, "restarts"),
        ({"tol_position": "a"}, "tol_position must be a number"),
        ({"tol_rotation": np.nan}, "tol_rotation must be a finite number > 0"),
        ({"max_iter": "5"}, "max_iter must be an integer"),
        ({"restarts": None}, "restarts must be an integer"),
        ({"restarts": 1.5}, "restarts must be an integer"),
        ({"base": np.eye(4) > 0}, "base must hold real numbers"),
    ],
)
def test_panda_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Panda(**kwargs)


def test_fk_and_dual_bad_input():
    arm = Panda()
    with pytest.raises(ValueError, match="shape"):
        arm.fk(np.zeros(6))
    with pytest.raises(ValueError, match="NaN or inf"):
        arm.fk([0, 0, 0, -1, 0, np.inf, 0])
    with pytest.raises(ValueError, match="finger"):
        arm.urdf_cfg(arm.q_default, finger=0.05)
    with pytest.raises(ValueError, match="finger must be an array of real numbers"):
        arm.urdf_cfg(arm.q_default, finger="a")
    with pytest.raises(ValueError, match="q contains NaN or inf"):
        arm.urdf_cfg(np.full(7, np.nan))
    rig = DualArm()
    right, left = paths.grasp_poses(paths.transport(20))
    with pytest.raises(ValueError, match="differ in length"):
        rig.ik_path(right, left[:10])
    first = rig.ik_path(right, left)
    # A bad left input is rejected before the right arm moves: its cache stays as it was.
    with pytest.raises(ValueError, match="q0_left outside the joint limits"):
        rig.ik_path(right + 0.01, left, q0_left=np.zeros(7))
    with pytest.raises(ValueError, match="NaN or inf"):
        rig.ik_path(right + 0.01, _nan(left))
    assert rig.right.ik_path(right).iterations.sum() == 0
    assert_array_equal(rig.right.ik_path(right).q, first.right.q)


def _nan(P: np.ndarray) -> np.ndarray:
    out = P.copy()
    out[2, 0] = np.nan
    return out


def test_package_docstring_example_runs():
    failures, tried = doctest.testmod(robots, verbose=False)
    assert tried > 0 and failures == 0


def test_ikmp_never_imports_robots():
    root = Path(__file__).resolve().parents[1] / "ikmp"
    for f in root.rglob("*.py"):
        assert not re.search(r"^\s*(from|import)\s+robots\b", f.read_text(), re.M), f


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("far", [10.0, 1e6, 1e300, -1e300])
def test_absurdly_far_targets_are_unreachable_not_overflowing(far):
    """A target far beyond reach (up to the largest floats) comes back not ok with its true,
    finite distance, without overflow; the reachable poses beside it are solved as before."""
    arm = Panda()
    P = paths.figure_eight(6)
    near = arm.ik_path(P)
    Q = P.copy()
    Q[3, :3] = [far, 0.0, far]
    res = arm.ik_path(Q)
    assert_array_equal(res.ok, [True, True, True, False, True, True])
    assert np.isfinite(res.position_error[3]) and res.position_error[3] > 0.5 * abs(far)
    assert_allclose(res.q[:3], near.q[:3])
    assert np.all((res.q >= arm.lower) & (res.q <= arm.upper))


def test_huge_quaternion_components_are_normalised():
    """A quaternion with components past 1e154 (its squared norm overflows) is still made a
    unit quaternion: once it became zero, and the arm was sent upside down and reported ok."""
    arm = Panda()
    t = arm.targets([[0.5, 0.0, 0.4, 0.0, 1e200, 0.0, 0.0], [0.5, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]])
    assert_allclose(t[0], t[1])
    res = arm.ik_path([[0.5, 0.0, 0.4, 0.0, 1e200, 0.0, 0.0]], warm_start=False)
    assert res.all_ok and quat_angle(res.pose[0, 3:], [0.0, 1.0, 0.0, 0.0]) < 1e-3


def test_a_reachable_first_pose_does_not_depend_on_the_previous_call():
    """Warm-started from a previous call whose first solution leads elsewhere (the tool turned
    over), a reachable first pose is still reached: from the start configuration too, then the
    restarts, as from scratch."""
    arm = Panda()
    good = [[0.5, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]]
    assert arm.ik_path(good).all_ok
    arm.ik_path([[0.5, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0]])  # the same length: the cache is used
    warm = arm.ik_path(good)
    assert warm.all_ok, (warm.position_error, warm.rotation_error)


def test_reachable_poses_after_an_unreachable_stretch_are_reached():
    """Leaving an unreachable pose, the nearest solution can leave the arm on a branch that does
    not lead back (the elbow stretched, joint 4 pinned at its limit): every later pose that is
    reachable on its own was then reported unreachable, 0.24 m off a target reached before."""
    arm = Panda()
    res = arm.ik_path([[0.45, 0.0, 0.4], [0.8, 0.0, 0.4], [0.45, 0.0, 0.4]])
    assert_array_equal(res.ok, [True, False, True])
    assert_allclose(res.q[2], res.q[0], atol=1e-6)  # the same target: the same solution
    line = np.stack([np.linspace(1.0, 0.4, 10), np.zeros(10), np.full(10, 0.6)], axis=1)
    path = paths.bump(paths.figure_eight(200), 100, shift=(0.4, 0.0, 0.0), width=10.0)
    for target in (line, path):
        alone = np.array([Panda().ik_path(target[i : i + 1]).ok[0] for i in range(len(target))])
        got = Panda().ik_path(target)
        assert alone.any() and not alone.all()
        assert_array_equal(got.ok, alone)
        assert_allclose(got.pose, arm.fk(got.q), atol=1e-12)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_huge_targets_with_a_base_do_not_overflow():
    """With a rotated or far base, the base-frame transform of a huge target overflowed: NaN
    poses and errors, or (identity base) a solve aimed at the base itself."""
    rot = np.eye(4)
    rot[:3, :3] = quat_to_matrix(axis_angle_quat([0.0, 0.0, 1.0], np.pi / 4))
    arm = Panda(rot)
    P = paths.figure_eight(6)
    P[3, :3] = [1.5e308, 1.5e308, 0.0]
    res = arm.ik_path(P)
    assert_array_equal(res.ok, [True, True, True, False, True, True])
    assert res.position_error[3] == np.inf  # (the true error is past the largest double)
    assert_allclose(res.pose, arm.fk(res.q), atol=1e-12)
    for target in ([1.5e308, 1.5e308, 0.0], [1e308, 1e308, 0.0]):
        r = Panda().ik_path([target])
        assert not r.ok[0] and r.position_error[0] > 1e307
        d = r.pose[0, :2] / np.linalg.norm(r.pose[0, :2])
        assert_allclose(d, [2**-0.5, 2**-0.5], atol=1e-3)  # stretched towards the target
    far = np.eye(4)
    far[0, 3] = -1e308
    r = Panda(far).ik_path([[1e308, 0.0, 0.5]])
    assert not r.ok[0] and np.all(np.isfinite(r.pose)) and r.position_error[0] == np.inf


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: paths.grasp_poses([[0.5, 0, 0.3, 0, 0, 0, 0]]), "norm < 0.1"),
        (lambda: paths.grasp_poses([[np.nan, 0, 0.3, 1, 0, 0, 0]]), "basket contains NaN"),
        (lambda: paths.grasp_poses({}), "basket must be an array of real numbers"),
        (lambda: paths.grasp_poses(paths.transport(3), half_width=-1.0), "half_width"),
        (lambda: paths.bump(paths.figure_eight(10), 5, width=0.0), "width must be"),
        (lambda: paths.bump(np.zeros(7), 0), r"poses must have shape \(T, 7\)"),
        (lambda: paths.bump(paths.figure_eight(10), 2.0), "index must be an integer"),
        (lambda: paths.bump(paths.figure_eight(10), 2, shift=(0, np.inf, 0)), "shift"),
        (lambda: paths.figure_eight(2.5), "n must be an integer"),
        (lambda: paths.figure_eight(10, center=(0, 0)), r"center must have shape \(3,\)"),
        (lambda: paths.figure_eight(10, half_height=np.nan), "half_height"),
        (lambda: paths.transport(0), "n must be >= 1"),
        (lambda: paths.transport(5, lift="a"), "lift must be a number"),
        (lambda: Panda(restarts=10**13), "restarts must be between 0 and 1000"),
        (lambda: robots_bench.run(0), "repeats must be an integer >= 1"),
    ],
)
def test_paths_and_bench_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_robots_bench_refuses_zero_repeats(capsys):
    with pytest.raises(SystemExit) as exc:
        robots_bench.main(["--repeats", "0"])
    assert exc.value.code == 2 and "--repeats must be at least 1" in capsys.readouterr().err
