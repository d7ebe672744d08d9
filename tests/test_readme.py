"""The README's library example runs, and its two set-up commands are the ones CI runs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _library_blocks() -> list[str]:
    section = README[README.index("## The library") : README.index("## Known limits")]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_library_example_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import ikmp

    # The example loads the reader's own demos from my_demos.csv: give it one.
    monkeypatch.chdir(tmp_path)
    ikmp.datasets.save_demos(ikmp.datasets.letter("A", n_demos=2), "my_demos.csv")
    namespace: dict[str, object] = {}
    exec(compile(_library_blocks()[0], "README.md", "exec"), namespace)
    mean, cov = namespace["mean"], namespace["cov"]
    assert mean.shape == (200, 2) and cov.shape == (200, 2, 2)  # type: ignore[attr-defined]
    assert float(capsys.readouterr().out) < 1e-5  # README: "~8e-7 (as a direct solve): met"
    assert namespace["m"].n_points == 200  # type: ignore[attr-defined]  # "replaces that point"
    assert namespace["own"].n_demos == 2  # type: ignore[attr-defined]


def test_robots_example_runs() -> None:
    namespace: dict[str, object] = {}
    block = _library_blocks()[1]
    exec(compile(block, "README.md", "exec"), namespace)
    res = namespace["res"]
    assert res.q.shape == (200, 7) and res.all_ok  # type: ignore[attr-defined]


def test_ci_runs_the_readme_test_command() -> None:
    commands = re.findall(r"```bash\n(pip install .*?)\n```", README)
    assert commands[:2] == [
        'pip install -e ".[demo]" && ikmp-demo',
        'pip install -e ".[test]" && python -m pytest -q',
    ]
    assert commands[1] in (ROOT / ".ci" / "run").read_text(encoding="utf-8")
