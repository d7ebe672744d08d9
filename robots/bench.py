"""Inverse-kinematics figures: ``python -m robots.bench [--repeats N]``.

1. A 200-pose figure-eight in front of one Panda: all reachable, errors <= 0.5 mm / 0.1 deg.
2. Re-solving it after one via-point moved 3 cm (a smooth bump): <= 1/3 of the time of solving
   from scratch (same run) and <= 10 ms, medians.
3. The dual-arm basket transport: both arms along 100 poses each, errors as in 1.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from robots import DualArm, IKResult, Panda, paths

MAX_POSITION_ERROR = 5e-4  # m
MAX_ROTATION_ERROR = np.deg2rad(0.1)  # rad
MAX_RESOLVE_RATIO = 1.0 / 3.0
MAX_RESOLVE_MS = 10.0


def _errors_ok(res: IKResult) -> bool:
    return bool(
        res.all_ok
        and res.position_error.max() <= MAX_POSITION_ERROR
        and res.rotation_error.max() <= MAX_ROTATION_ERROR
    )


def _describe(name: str, res: IKResult) -> str:
    jump = np.abs(np.diff(res.q, axis=0)).max() if len(res.q) > 1 else 0.0
    return (
        f"{name}: {int(res.ok.sum())}/{len(res.ok)} reached, max position error "
        f"{res.position_error.max() * 1e3:.4f} mm, max rotation error "
        f"{np.rad2deg(res.rotation_error.max()):.5f} deg, max joint jump {jump:.4f} rad, "
        f"iterations/pose {res.iterations.mean():.2f}"
    )


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def run(repeats: int = 30) -> bool:
    """Measure and print the figures; True when every figure is met."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    arm = Panda()
    path = paths.figure_eight(200)
    dragged = paths.bump(path, 100, shift=(0.0, 0.0, 0.03), width=8.0)
    arm.ik_path(path)  # warm up the interpreter paths once

    cold_ms, warm_ms = [], []
    for _ in range(repeats):
        arm.clear_cache()
        t0 = time.perf_counter()
        cold = arm.ik_path(path)
        t1 = time.perf_counter()
        warm = arm.ik_path(dragged)
        t2 = time.perf_counter()
        cold_ms.append((t1 - t0) * 1e3)
        warm_ms.append((t2 - t1) * 1e3)
    c, w = float(np.median(cold_ms)), float(np.median(warm_ms))
    reference = Panda().ik_path(dragged)  # the dragged path solved from scratch

    print("== Panda, 200-pose figure-eight (TCP panda_hand_tcp) ==")
    fig1 = _errors_ok(cold)
    print(f"[{_verdict(fig1)}] {_describe('from scratch', cold)}")
    print(
        f"  solve from scratch: median {c:.2f} ms over {repeats} runs ({c / 200 * 1e3:.1f} us/pose)"
    )
    moved = np.linalg.norm(dragged[:, :3] - path[:, :3], axis=1)
    fig2 = w <= MAX_RESOLVE_RATIO * c and w <= MAX_RESOLVE_MS and _errors_ok(warm)
    print(
        f"[{_verdict(fig2)}] re-solve after a 3 cm drag ({int((moved > 0).sum())} poses moved): "
        f"median {w:.2f} ms, ratio to scratch {w / c:.3f} (limit {MAX_RESOLVE_RATIO:.3f}), "
        f"limit {MAX_RESOLVE_MS:.0f} ms"
    )
    print(f"  {_describe('re-solved', warm)}")
    print(
        f"  re-solved vs solved from scratch: max |dq| {np.abs(warm.q - reference.q).max():.2e} rad"
    )

    rig = DualArm()
    right, left = paths.grasp_poses(paths.transport(100))
    rig.ik_path(right, left)
    dual_ms = []
    for _ in range(repeats):
        rig.clear_cache()
        t0 = time.perf_counter()
        dual = rig.ik_path(right, left)
        dual_ms.append((time.perf_counter() - t0) * 1e3)
    print("== Dual-arm basket transport, 100 poses per arm ==")
    print(f"  bases: right {rig.right.base[:3, 3]}, left {rig.left.base[:3, 3]} (world, m)")
    fig3 = _errors_ok(dual.right) and _errors_ok(dual.left)
    print(f"[{_verdict(fig3)}] both arms within tolerance")
    print(f"  {_describe('right', dual.right)}")
    print(f"  {_describe('left', dual.left)}")
    print(f"  both arms from scratch: median {float(np.median(dual_ms)):.2f} ms")
    _datasets_demos(rig)
    return fig1 and fig2 and fig3


def _datasets_demos(rig: DualArm) -> None:
    """For information: the transport demonstrations of ``ikmp.datasets``, when present."""
    try:
        from ikmp.datasets import transport
    except ImportError as exc:
        print(f"(ikmp.datasets transport demos skipped: {exc})")
        return
    demos = transport(n_demos=5, n_samples=100, random_state=0)
    print("== ikmp.datasets transport demos (5 x 100 poses per arm, for information) ==")
    for k, (right, left) in enumerate(zip(demos.right.outputs, demos.left.outputs, strict=True)):
        res = rig.ik_path(right, left, warm_start=False)
        ok = _errors_ok(res.right) and _errors_ok(res.left)
        print(f"[{_verdict(ok)}] demo {k}: {_describe('right', res.right)}")
        print(f"         {_describe('left', res.left)}")


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit status 0 when every figure is met."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="timed runs per figure (>= 1)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    return 0 if run(args.repeats) else 1


if __name__ == "__main__":
    raise SystemExit(main())
