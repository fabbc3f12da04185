"""The README is a newcomer's: short, its commands early, its Python quick start runnable as
written; the documents name modules and examples that exist."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def test_the_readme_is_short_and_gives_its_commands_first() -> None:
    lines = README.splitlines()
    assert len(lines) <= 120, len(lines)
    first = next(i for i, line in enumerate(lines) if line.startswith("make "))
    assert first < 40 and lines[first].startswith("make demo") and lines[first + 1].startswith("make test")


def test_the_readme_python_quick_start_runs_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert len(blocks) == 1
    script = tmp_path / "quick_start.py"
    script.write_text(blocks[0])
    monkeypatch.chdir(tmp_path)
    names = runpy.run_path(str(script))
    # The complete model of the default plant: its 1 ms lag, which the compensator inverts, and
    # no bending mode (nothing to shape).
    assert names["full"].lag_tau_s == pytest.approx(1e-3, rel=0.05) and names["full"].bending is None
    assert names["fit"].usable


@pytest.mark.parametrize("doc", ["README.md", "docs/design.md", "bench/README.md"])
def test_the_files_the_documents_name_exist(doc: str) -> None:
    text = (ROOT / doc).read_text()
    named = set(re.findall(r"`((?:examples|bench|docs|tests|python/piezolin|crates)/[\w./-]+)`", text))
    missing = sorted(p for p in named if not (ROOT / p.rstrip("/")).exists())
    assert missing == []
