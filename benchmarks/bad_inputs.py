"""Runs the bad-input corpus (tests/corpus.py) through the command line and counts the outcomes.

.venv/bin/python benchmarks/bad_inputs.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from corpus import CASES, make_base, run_case  # noqa: E402


def main() -> None:
    import logging

    logging.disable(logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        base = make_base(Path(tmp) / "base")
        results = []
        for i, case in enumerate(CASES):
            work = Path(tmp) / f"case{i}"
            work.mkdir()
            r = run_case(case, base, work)
            results.append(r)
            print(f"{r['outcome']:>6} {'ok ' if r.get('handled') else 'BAD'} {case.name}: {r['detail'][:110]}")
    crashes = sum(r["outcome"] == "crash" for r in results)
    handled = sum(bool(r.get("handled")) for r in results)
    print(f"\n{len(results)} bad inputs tried, {handled} handled as expected (clear error or logged skip/warning), {crashes} crashes")


if __name__ == "__main__":
    main()
