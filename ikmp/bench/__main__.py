"""Command line of the benchmarks: ``python -m ikmp.bench <sub-command>`` (also ``ikmp-bench``).

Sub-commands: ``core`` (iKMP / MiKMP against a Cholesky refit, moves, Table I rows, memory),
``writing`` / ``obstacle`` / ``transport`` (the paper's Tables I-IV, every method), ``scaling``
(update time against N with growth exponents) and ``all``. Output: a Markdown report on stdout,
``--json PATH`` (written atomically), ``--plot DIR`` (PNG, needs matplotlib). Timings run with one
BLAS thread (threadpoolctl). Exit status 2 when a benchmark cannot run as asked (e.g. an N too
large for the machine's memory); 1 with ``--strict`` when a target fails.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from threadpoolctl import threadpool_limits

from .. import datasets
from . import core, scaling, tasks
from ._util import BenchError, clean, fmt_check, machine_info, write_json_atomic

SUBCOMMANDS = ("core", "writing", "obstacle", "transport", "scaling", "all")


def _int_list(text: str) -> list[int]:
    try:
        out = [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of integers, got {text!r}"
        ) from None
    if not out or any(n < 1 for n in out):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return out


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", metavar="PATH", help="write the results as JSON to PATH")
    common.add_argument("--plot", metavar="DIR", help="write PNG figures to DIR (matplotlib)")
    common.add_argument(
        "--repeats",
        type=_positive_int,
        default=None,
        help="timed repetitions per measurement (default depends on the bench)",
    )
    common.add_argument(
        "--quick",
        action="store_true",
        help="tiny sizes and one repetition (for tests; figures mean nothing)",
    )
    common.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    common.add_argument(
        "--strict", action="store_true", help="exit with status 1 when a PASS/FAIL target fails"
    )
    p = argparse.ArgumentParser(
        prog="python -m ikmp.bench",
        description="Benchmarks of ikmp: the paper's tables reproduced beside the baselines.",
    )
    sub = p.add_subparsers(dest="command", metavar="{" + ",".join(SUBCOMMANDS) + "}")
    sub.required = True
    c = sub.add_parser("core", parents=[common], help="iKMP / MiKMP vs a Cholesky refit")
    c.add_argument(
        "--n",
        type=_int_list,
        default=None,
        help="sizes of the replace sweep (default 250,500,1000,2000)",
    )
    c.add_argument(
        "--memory-n",
        type=int,
        default=None,
        help="size of the memory measurement (default 5000; 0 skips it)",
    )
    w = sub.add_parser("writing", parents=[common], help="Table I: letters, N=200, D=2")
    w.add_argument(
        "--letters",
        nargs="+",
        choices=datasets.letters(),
        default=["A", "G"],
        metavar="LETTER",
        help="letters to write (default: A G)",
    )
    sub.add_parser("obstacle", parents=[common], help="Table II: figure-eight, N=100, D=3")
    sub.add_parser("transport", parents=[common], help="Tables III-IV: dual-arm transport")
    s = sub.add_parser("scaling", parents=[common], help="update time against N, D=3")
    s.add_argument(
        "--n",
        type=_int_list,
        default=None,
        help=f"sizes (default {','.join(map(str, scaling.DEFAULT_N))})",
    )
    s.add_argument(
        "--kmp-max-n", type=int, default=2000, help="largest N for the batch KMP (default 2000)"
    )
    sub.add_parser("all", parents=[common], help="core, writing, obstacle, transport, scaling")
    return p


def _run_core(a: argparse.Namespace, progress: bool) -> tuple[dict, str]:
    if a.quick:
        res = core.run(
            [60, 120],
            move_n=120,
            mixture_n=120,
            memory_n=200,
            repeats=a.repeats or 2,
            task_repeats=1,
            progress=progress,
        )
    else:
        ns = getattr(a, "n", None) or [250, 500, 1000, 2000]
        mem = getattr(a, "memory_n", None)
        res = core.run(
            ns,
            move_n=1000,
            mixture_n=1000,
            memory_n=5000 if mem is None else (mem or None),
            repeats=a.repeats or 5,
            task_repeats=7,
            progress=progress,
            # More slots than the other tables: these cells are held against a 3x bound.
            mixture_repeats=a.repeats or 15,
        )
    return res, core.markdown(res)


def _run_task(name: str, a: argparse.Namespace, progress: bool) -> tuple[dict, str]:
    # 15: at 7 the ratios between methods of sub-millisecond updates varied by +-20% from run to
    # run on 2 cores (the writing figure 2.4-4.0 in five runs; 2.65-3.04 at 21 repeats).
    repeats = a.repeats or (1 if a.quick else 15)
    if name == "writing":
        letters = tuple(getattr(a, "letters", None) or ("A", "G"))
        runs = [("writing", tasks.writing_settings(letters))]
    elif name == "obstacle":
        runs = [("obstacle", [tasks.obstacle_setting()])]
    else:
        sts = tasks.transport_settings()
        runs = [(st.name, [st]) for st in sts]
    results = []
    md = []
    checks: list[dict] = []
    for task, sts in runs:
        r = tasks.run_task(task, sts, tasks.METHODS, repeats, progress)
        results.append(r)
        md.append(tasks.markdown(r))
        checks += tasks.task_checks(r)
    res = {"bench": name, "tables": results, "checks": checks}
    return res, "\n\n".join(md)


def _run_scaling(a: argparse.Namespace, progress: bool) -> tuple[dict, str]:
    if a.quick:
        ns = getattr(a, "n", None) or [40, 80, 160]
        res = scaling.run(
            ns,
            repeats=a.repeats or 1,
            kmp_max_n=getattr(a, "kmp_max_n", 2000),
            fit_min=40,
            progress=progress,
        )
    else:
        ns = getattr(a, "n", None) or list(scaling.DEFAULT_N)
        res = scaling.run(
            ns, repeats=a.repeats or 3, kmp_max_n=getattr(a, "kmp_max_n", 2000), progress=progress
        )
    return res, scaling.markdown(res)


def _run(command: str, a: argparse.Namespace, progress: bool) -> tuple[dict, str]:
    if command == "core":
        return _run_core(a, progress)
    if command in ("writing", "obstacle", "transport"):
        return _run_task(command, a, progress)
    if command == "scaling":
        return _run_scaling(a, progress)
    raise BenchError(f"unknown sub-command {command!r}")  # pragma: no cover - argparse checks


def plots(res: dict[str, Any], directory: str) -> list[str]:
    """PNG figures of a result (one per table); returns the paths written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise BenchError("--plot needs matplotlib: pip install -e '.[plot]'") from None
    os.makedirs(directory, exist_ok=True)
    runs = res["runs"] if res.get("bench") == "all" else {res["bench"]: res}
    paths = []
    for name, r in runs.items():
        if name == "scaling":
            fig, ax = plt.subplots(figsize=(5, 4))
            for m in scaling.MODELS:
                pts = sorted((int(n), s["median"]) for n, s in r["times"][m].items())
                if pts:
                    e = r["exponent"][m]
                    lab = m if e is None else f"{m} (slope {e:.2f})"
                    ax.loglog([p[0] for p in pts], [p[1] for p in pts], "o-", label=lab)
            ax.set_xlabel("N")
            ax.set_ylabel("replace + prediction [s]")
            ax.legend()
            ax.grid(True, which="both", alpha=0.3)
        elif name == "core":
            fig, ax = plt.subplots(figsize=(5, 4))
            ns = [row["N"] for row in r["replace"]]
            for key, lab in (("refit", "Cholesky refit"), ("iKMP", "iKMP"), ("MiKMP", "MiKMP")):
                ax.loglog(ns, [row[key]["median"] for row in r["replace"]], "o-", label=lab)
            ax.set_xlabel("N")
            ax.set_ylabel("replace + prediction [s]")
            ax.legend()
            ax.grid(True, which="both", alpha=0.3)
        else:
            tables = r["tables"]
            fig, axes = plt.subplots(1, len(tables), figsize=(5 * len(tables), 4), squeeze=False)
            for ax, t in zip(axes[0], tables, strict=True):
                names = list(t["methods"])
                vals = [t["methods"][m]["update"]["median"] for m in names]
                ax.bar(range(len(names)), vals)
                ax.set_yscale("log")
                ax.set_xticks(range(len(names)), names, rotation=45, ha="right")
                ax.set_ylabel("update [s]")
                ax.set_title(t["task"])
        fig.tight_layout()
        path = os.path.join(directory, f"bench-{name}.png")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    a = build_parser().parse_args(argv)
    progress = not a.no_progress
    if a.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print("error: --plot needs matplotlib: pip install -e '.[plot]'", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    try:
        with threadpool_limits(1):
            if a.command == "all":
                runs = {}
                md = []
                checks: list[dict] = []
                for cmd in ("core", "writing", "obstacle", "transport", "scaling"):
                    r, text = _run(cmd, a, progress)
                    runs[cmd] = r
                    md.append(text)
                    checks += r.get("checks", [])
                res: dict[str, Any] = {"bench": "all", "runs": runs, "checks": checks}
                text = "\n\n".join(md)
            else:
                res, text = _run(a.command, a, progress)
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res["machine"] = machine_info()
    res["seconds"] = time.perf_counter() - t0  # wall time of the whole run
    res["quick"] = bool(a.quick)
    checks = res.get("checks", [])
    out = [
        f"## ikmp benchmark: {a.command}" + (" (quick: figures mean nothing)" if a.quick else ""),
        "",
        text,
    ]
    if checks:
        out += ["", "Targets:", ""] + [f"- {fmt_check(c)}" for c in checks]
    print("\n".join(out))
    if a.json:
        write_json_atomic(a.json, clean(res))
        print(f"\n(JSON written to {a.json})", file=sys.stderr)
    if a.plot:
        try:
            for p in plots(res, a.plot):
                print(f"(figure written to {p})", file=sys.stderr)
        except BenchError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    if a.strict and any(not c["passed"] for c in checks):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
