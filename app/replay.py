"""Replay a saved session headless: ``python -m app.replay FILE --check``.

Re-applies every recorded action on a fresh session (no browser, no waiting) and compares the
final adapted trajectories with those the file recorded. Exit status: 0 when they agree within
``--atol``, 1 when they differ (or a recorded or replayed trajectory holds NaN or inf), 2 when
the file cannot be replayed (not a regular file, over the size cap, malformed, or an action the
session refuses).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from .session import compare_final, parse_session, read_session_file, replay_actions


def _tolerance(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.replay", description=__doc__.splitlines()[0])
    p.add_argument("file", type=Path, help="session file (JSON)")
    p.add_argument(
        "--check",
        action="store_true",
        help="exit non-zero when the final trajectories differ from the recorded ones",
    )
    # A replay in the tab repeats the live computations (bit-exact on the same machine); this one
    # asks for no plots or robot poses in between, which the kept products of the solves follow,
    # so it may differ by rounding. Another machine's BLAS rounds differently too, and the
    # ill-conditioned solves (sigma_bar = 1e-9 I) amplify that; 1 um (trajectories are in
    # metres) absorbs it and still catches any real difference.
    p.add_argument(
        "--atol", type=_tolerance, default=1e-6, help="tolerance of --check (default 1e-6)"
    )
    args = p.parse_args(argv)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    try:
        doc = parse_session(read_session_file(args.file))
        t0 = time.perf_counter()
        session = replay_actions(doc)
        elapsed = time.perf_counter() - t0
    except (OSError, ValueError) as exc:
        print(f"replay: {args.file}: {exc}", file=sys.stderr)
        return 2
    print(
        f"replay: {args.file}: task {doc['task']}, {len(doc['actions'])} actions replayed in "
        f"{elapsed:.2f} s"
    )
    if not args.check:
        return 0
    try:
        err = compare_final(doc, session)
    except ValueError as exc:
        print(f"replay: check failed: {exc}", file=sys.stderr)
        return 1
    if err > args.atol:
        print(
            f"replay: check FAILED: trajectories differ by up to {err:.3e} (> {args.atol:g})",
            file=sys.stderr,
        )
        return 1
    print(f"replay: check passed: largest difference {err:.3e} (<= {args.atol:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
