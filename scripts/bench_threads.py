"""Updates and predictions with one BLAS thread against the process's threads (ikmp._blas).

Times one via-point replace + first prediction (the core benchmark's operation, N = 1000, D = 3)
for iKMP and MiKMP (M = 4) with the BLAS allowed ``--threads`` threads, once with
``ikmp.set_update_threads(1)`` (the default) and once with ``set_update_threads(None)`` (BLAS
left alone), interleaved; prints medians and the ratio.

Usage: ``python scripts/bench_threads.py [--n 1000] [--threads 2] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--threads", type=int, default=2, help="BLAS threads of the process")
    p.add_argument("--repeats", type=int, default=3, help="passes over 15 replace slots")
    a = p.parse_args(argv)
    from threadpoolctl import threadpool_limits

    import ikmp
    from ikmp.bench.core import HYPER, _query, _slots, core_reference

    ref = core_reference(a.n)
    q = _query(ref)
    scale = float(np.linalg.norm(np.ptp(ref.mu, axis=0)))
    models = {
        "iKMP": ikmp.InstantKMP(ref, **HYPER),
        "MiKMP": ikmp.MixtureKMP(ref, n_models=4, **HYPER),
    }
    times: dict[tuple[str, str], list[float]] = {}
    with threadpool_limits(a.threads, user_api="blas"):
        for _ in range(a.repeats):
            for j in _slots(a.n, 15):
                for setting, n_threads in (("one thread", 1), ("process threads", None)):
                    ikmp.set_update_threads(n_threads)
                    for name, m in models.items():
                        t0 = time.perf_counter()
                        vid = m.add_via_point(ref.s[j], ref.mu[j] + 0.01 * scale, 1e-9)
                        m.predict(q)
                        times.setdefault((name, setting), []).append(time.perf_counter() - t0)
                        m.remove_via_point(vid)
    ikmp.set_update_threads(1)
    print(
        f"N = {a.n}, D = 3, BLAS threads of the process: {a.threads}; medians of replace + predict"
    )
    for name in models:
        one = float(np.median(times[(name, "one thread")]))
        proc = float(np.median(times[(name, "process threads")]))
        print(
            f"{name}: one thread {one * 1e3:.1f} ms, process threads {proc * 1e3:.1f} ms, "
            f"ratio {proc / one:.2f}x"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
