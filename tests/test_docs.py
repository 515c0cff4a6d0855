"""The documentation's code runs: every ```python block of README.md and of each page of docs/, in
order, in one namespace per page.

A page can mark a block that must not run (a long command, a fragment) with ```python no-run.
"""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"^```python( no-run)?\n(.*?)^```", re.M | re.S)


def blocks(page: pathlib.Path) -> list[str]:
    return [m.group(2) for m in BLOCK.finditer(page.read_text()) if not m.group(1)]


PAGES = [p for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))] if blocks(p)]


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_page_code_runs(page, monkeypatch):
    monkeypatch.chdir(ROOT)  # the pages' paths are relative to the repository's root
    namespace = {"__name__": f"docs.{page.stem}"}
    for i, code in enumerate(blocks(page)):
        try:
            exec(compile(code, f"{page.name}[block {i}]", "exec"), namespace)
        except Exception as e:
            raise AssertionError(f"{page.name}, code block {i} failed: {type(e).__name__}: {e}") from e


def test_the_tutorials_system_is_its_example_file():
    """The tutorial's first block is ``docs/examples/ring.py``, the file its command lines train."""
    page = ROOT / "docs" / "bring_your_own_system.md"
    assert blocks(page)[0] == (ROOT / "docs" / "examples" / "ring.py").read_text()
