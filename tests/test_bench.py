"""The benchmark command: every sub-command in --quick mode, its JSON and Markdown, bad input.

No timed assertions: the figures of a --quick run mean nothing; only their form is checked.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ikmp.bench import __main__ as bench
from ikmp.bench import _util, scaling

ROOT = Path(__file__).resolve().parent.parent


def _run(capsys: pytest.CaptureFixture[str], tmp_path: Path, *args: str) -> tuple[dict, str]:
    path = tmp_path / f"{args[0]}.json"
    rc = bench.main([*args, "--quick", "--no-progress", "--json", str(path)])
    out = capsys.readouterr().out
    assert rc == 0
    data = json.loads(path.read_text())  # valid JSON (no NaN: allow_nan=False when writing)
    assert data["quick"] is True
    assert data["machine"]["blas_threads"] == 1
    return data, out


def _finite_stats(s: dict) -> None:
    assert s["n"] >= 1
    assert 0.0 < s["min"] <= s["median"] <= s["max"]


def test_core_quick(capsys, tmp_path):
    data, out = _run(capsys, tmp_path, "core")
    assert data["bench"] == "core"
    assert [r["N"] for r in data["replace"]] == [60, 120]
    for row in data["replace"]:
        for key in ("refit", "iKMP", "MiKMP"):
            _finite_stats(row[key])
        # iKMP and the independent Cholesky refit predict the same trajectory.
        assert row["iKMP_vs_refit_max_mean_diff"] < 1e-6
    _finite_stats(data["move"]["iKMP_move"])
    fixed = data["mixture_fixed_cost"]
    assert fixed["N"] == 40
    for key in ("iKMP_append_0.01_evicted", "MiKMP_append_0.01_warm"):
        _finite_stats(fixed[key])
    assert "The same cells at N=40 (local models of 10 points" in out
    mem = data["memory"]
    assert len(mem["updates"]) == 2
    assert all(u["peak_bytes"] > 0.9 * mem["dense_matrix_bytes"] for u in mem["updates"])
    assert set(data["writing_table_I"]["methods"]) == {"KMP", "mixture of KMPs", "iKMP", "MiKMP"}
    names = [c["name"] for c in data["checks"]]
    assert any("move" in n for n in names) and any("MiKMP (M=4)" in n for n in names)
    for c in data["checks"]:
        assert ("PASS: " + c["name"] in out) or ("FAIL: " + c["name"] in out)
    assert "| N | refit | iKMP |" in out


@pytest.mark.parametrize("command", ["writing", "obstacle", "transport"])
def test_tasks_quick(capsys, tmp_path, command):
    data, out = _run(capsys, tmp_path, command)
    tables = data["tables"]
    assert len(tables) == (2 if command == "transport" else 1)
    for t in tables:
        methods = t["methods"]
        expected = {"NS-KMP", "KMP", "mixture of KMPs", "iKMP", "MiKMP", "MiKMP parallel"}
        if t["task"] != "transport-left":
            expected.add("ProMP")
        else:
            assert "ProMP" in t["skipped"]
        assert set(methods) == expected
        for r in methods.values():
            for key in ("update", "move", "predict_1", "predict_N"):
                _finite_stats(r[key])
            for e in r["errors"].values():
                assert len(e["adaptation"]) == len(t["settings"][0]["desired_points"])
                assert np.isfinite(e["shape_rmse"])
        assert methods["KMP"]["update_speedup_vs_KMP"] == pytest.approx(1.0)
        # The exact KMP variants pass through the desired points (sigma_bar = 1e-9 I).
        for name in ("KMP", "iKMP", "MiKMP"):
            worst = max(e["adaptation_max"] for e in methods[name]["errors"].values())
            assert worst < 1e-3
        assert t["paper"], "the paper's published times are printed beside ours"
        assert f"### {t['task']}" in out
    assert "NS-KMP" in out and "paper update" in out


def test_scaling_quick(capsys, tmp_path):
    data, out = _run(capsys, tmp_path, "scaling")
    assert data["N"] == [40, 80, 160]
    for m in scaling.MODELS:
        assert set(data["times"][m]) == {"40", "80", "160"}
        assert data["exponent"][m] is not None
    assert "exponent" in out


def test_growth_exponent_is_a_log_log_slope():
    ns = [100, 200, 400, 800]
    assert scaling.growth_exponent(ns, [1e-6 * n**3 for n in ns], 100) == pytest.approx(3.0)
    assert scaling.growth_exponent(ns, [2e-5 * n**2 for n in ns], 200) == pytest.approx(2.0)
    assert scaling.growth_exponent(ns, [1.0] * 4, 900) is None


def test_memory_refused_before_allocating(capsys, monkeypatch):
    rc = bench.main(["scaling", "--n", "100,1000000", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "N=1000000" in err and "GiB" in err and "refusing before allocating" in err
    # The same check with a small machine: 1000 points of D = 3 need ~0.6 GiB.
    monkeypatch.setattr(scaling, "available_memory", lambda: 100 * 2**20)
    with pytest.raises(_util.BenchError, match="N=1000"):
        scaling.check_sizes([1000], scaling.MODELS)
    monkeypatch.setattr(_util, "available_memory", lambda: 100 * 2**20)
    with pytest.raises(_util.BenchError, match="choose a smaller N"):
        _util.check_memory(4 * _util.dense_bytes(1000, 3), "a test")


def test_bad_subcommand_and_setting(capsys):
    with pytest.raises(SystemExit) as e:
        bench.main(["nope"])
    assert e.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench.main(["writing", "--letters", "not-a-letter"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        bench.main(["scaling", "--n", "ten"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        bench.main([])
    assert e.value.code == 2


def test_entry_point_module_runs():
    r = subprocess.run(
        [sys.executable, "-m", "ikmp.bench", "bogus"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "invalid choice" in r.stderr


def test_plot(capsys, tmp_path):
    if importlib.util.find_spec("matplotlib") is None:
        pytest.skip("matplotlib (the plot extra) is not installed")
    rc = bench.main(["scaling", "--quick", "--no-progress", "--plot", str(tmp_path / "fig")])
    assert rc == 0
    png = tmp_path / "fig" / "bench-scaling.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_readme_rewrites_only_the_section(capsys, tmp_path):
    spec = importlib.util.spec_from_file_location("bench_readme", ROOT / "scripts/bench_readme.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = tmp_path / "scaling.json"
    assert bench.main(["scaling", "--quick", "--no-progress", "--json", str(path)]) == 0
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{mod.START}\nold text\n{mod.END}\noutro\n")
    # A quick run is refused: the README takes real figures only.
    with pytest.raises(SystemExit, match="quick"):
        mod.main(["--json", str(path), "--readme", str(readme)])
    data = json.loads(path.read_text())
    data["quick"] = False
    path.write_text(json.dumps(data))
    assert mod.main(["--json", str(path), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("intro\n" + mod.START + "\n## Benchmarks")
    assert text.endswith(mod.END + "\noutro\n")
    assert "old text" not in text and "| N | KMP (refit) | iKMP | MiKMP (M=4) |" in text
    readme.write_text("no markers\n")
    with pytest.raises(SystemExit, match="must contain"):
        mod.main(["--json", str(path), "--readme", str(readme)])
