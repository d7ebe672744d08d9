"""A batch of desired points: following the kept query products against computing them afresh.

For each size (``n`` reference points, ``D`` outputs, ``Q`` queries) and batch length ``k``,
times ``add_via_points`` of ``k`` points + the first prediction at the ``Q`` queries (whose
covariance products were kept from the prediction before), twice, interleaved: with the products
followed through every update and with them dropped before the batch and computed afresh by the
prediction. Prints medians, the ratio followed / afresh, which of the two the library's rule
(:data:`ikmp.instant.FOLLOWS_PER_RECOMPUTE`) picks (a good rule picks afresh where the ratio is
above 1) and the refits made while timing (followed / afresh: a refit is a pause of its own,
which can land in either column's samples).

Usage: ``python scripts/bench_follow.py [--repeats 9]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ikmp
from ikmp import instant

#: (n, D, Q): a transport local model with a plot's queries, the writing task, the core
#: benchmark's local model and iKMP with its 5 queries.
SIZES = ((30, 6, 100), (200, 2, 200), (250, 3, 5), (250, 3, 100), (1000, 3, 5))
BATCHES = (2, 3, 6, 12)


def reference(n: int, D: int) -> ikmp.ReferenceTrajectory:
    t = np.linspace(0.0, 1.0, n)
    rng = np.random.default_rng(0)
    mu = np.stack([np.sin(3.0 * (d + 1) * t) for d in range(D)], axis=1)
    A = 0.01 * rng.standard_normal((n, D, D))
    sigma = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(D)
    return ikmp.ReferenceTrajectory(t, mu, sigma)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=9)
    a = p.parse_args(argv)
    rule = instant.FOLLOWS_PER_RECOMPUTE
    print(f"FOLLOWS_PER_RECOMPUTE = {rule}; medians of {a.repeats}")
    print("   n  D    Q   m   k   followed     afresh  followed/afresh  rule      refits")
    for n, D, Q in SIZES:
        model = ikmp.InstantKMP(reference(n, D), kh=20.0, lambda_mean=1.0, lambda_cov=2.0)
        q = np.linspace(0.0, 1.0, Q)
        m = n * D
        for k in BATCHES:
            times: dict[str, list[float]] = {"followed": [], "afresh": []}
            refits = {"followed": 0, "afresh": 0}
            for r in range(a.repeats):
                S = (0.5 + r + np.arange(k)) / (a.repeats + k + 1)  # a new place each repeat
                Y = np.zeros((k, D))
                for how in ("followed", "afresh")[:: 1 if r % 2 == 0 else -1]:  # alternated
                    model.predict(q)  # products kept at q
                    saved = instant.FOLLOWS_PER_RECOMPUTE
                    instant.FOLLOWS_PER_RECOMPUTE = 0 if how == "followed" else 10**9
                    r0 = model.n_refits
                    try:
                        t0 = time.perf_counter()
                        ids = model.add_via_points(S, Y, 1e-6)
                        model.predict(q)
                        times[how].append(time.perf_counter() - t0)
                        refits[how] += model.n_refits - r0
                    finally:
                        instant.FOLLOWS_PER_RECOMPUTE = saved
                    model.remove_via_points(ids)
            f, g = (float(np.median(times[h])) for h in ("followed", "afresh"))
            pick = "afresh" if k * rule > m else "followed"
            print(
                f"{n:4d} {D:2d} {Q:4d} {m:4d} {k:3d} {f * 1e3:8.2f} ms {g * 1e3:7.2f} ms "
                f"{f / g:15.2f}  {pick:8s}  {refits['followed']}/{refits['afresh']}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
