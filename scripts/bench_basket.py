"""The transport task's basket action in the app's session, without a browser.

A basket clears the desired points and adds three per arm (start, pick, place), in one
transaction over both arms' mixtures (``ikmp.kmp.all_or_nothing``), then predicts both arms at
the plot's queries (``Session.refresh``). Prints the time of each of ``--trials`` baskets
(alternating top and bottom) and their median and maximum, with the library's default BLAS
threads for updates (one) and, for comparison, with BLAS left alone (``--compare``:
``ikmp.set_update_threads(None)``, i.e. the process's threads everywhere).

Usage: ``python scripts/bench_basket.py [--trials 12] [--compare]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def baskets(trials: int) -> list[float]:
    from app.session import Session

    s = Session("transport")
    out = []
    for k in range(trials):
        t0 = time.perf_counter()
        s.apply({"type": "basket", "which": "top" if k % 2 else "bottom"})
        out.append(time.perf_counter() - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=12)
    p.add_argument("--compare", action="store_true", help="also with BLAS threads left alone")
    a = p.parse_args(argv)
    import ikmp

    runs = [("one update thread (default)", 1)]
    if a.compare:
        runs.append(("BLAS threads left alone", None))
    for label, threads in runs:
        ikmp.set_update_threads(threads)
        try:
            ts = np.array(baskets(a.trials)) * 1e3
        finally:
            ikmp.set_update_threads(1)
        print(f"{label}: median {np.median(ts):.1f} ms, max {ts.max():.1f} ms")
        print("  " + " ".join(f"{t:.1f}" for t in ts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
