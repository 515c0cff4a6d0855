"""The product describes the software; the git history keeps the story of its making.

No tracked file (code, docs, scripts, result files' names) tells how or when the project was
made: work periods, tracker numbers, rounds of work, commits named as the present state, or a
state dated to the day of writing. Data files (JSON, images, arrays) are checked by name only.
"""

import pathlib
import re
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
HISTORY = re.compile(r"\bsessions?\b|\bissue [0-9]+|\bround [0-9]+|\bHEAD [0-9a-f]{7}|\btoday's\b", re.I)
DATA = (".json", ".jsonl", ".png", ".gif", ".npz", ".csv", ".pdf")


def tracked() -> list[str]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [f for f in out.splitlines() if (ROOT / f).is_file()]


def test_no_development_history_in_the_product():
    found = []
    for name in tracked():
        if HISTORY.search(name):
            found.append(f"{name}: the file's name")
        if name.endswith(DATA) or name == pathlib.Path(__file__).relative_to(ROOT).as_posix():
            continue
        try:
            lines = (ROOT / name).read_text().splitlines()
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(lines, 1):
            if HISTORY.search(line):
                found.append(f"{name}:{i}: {line.strip()[:100]}")
    assert not found, "development history in the product:\n" + "\n".join(found)
