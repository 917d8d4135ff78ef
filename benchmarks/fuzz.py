"""Fuzz every reader of user files with many more inputs than the test suite, and count.

    .venv/bin/python benchmarks/fuzz.py [--examples 2000]

Per reader: inputs tried, loaded as valid records, refused with the workbench's own error naming
the file, and crashes (anything else; listed with the first few messages). See tests/fuzzing.py.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from benchmarks.backends import machine  # noqa: E402


def main() -> None:
    import logging
    import warnings

    from hypothesis import HealthCheck, given, settings

    logging.disable(logging.WARNING)  # the readers' warnings about dropped rows, thousands of them
    warnings.simplefilter("ignore")

    from fuzzing import READERS, Crash, try_input

    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", type=int, default=2000, help="inputs per reader")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    report = {}
    for reader in READERS:
        counts = {"tried": 0, "loaded": 0, "refused": 0, "crashes": 0}
        crashes: list[str] = []

        def one(data):
            counts["tried"] += 1
            try:
                counts[try_input(reader, data)] += 1
            except Crash as exc:
                counts["crashes"] += 1
                if len(crashes) < 5:
                    crashes.append(str(exc)[:300])

        t0 = time.perf_counter()
        settings(max_examples=args.examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))(given(reader.strategy())(one))()
        counts["seconds"] = round(time.perf_counter() - t0, 1)
        report[reader.name] = {**counts, "crash_messages": crashes}
        print(
            f"{reader.name:<22} tried {counts['tried']:>6}  loaded {counts['loaded']:>6}  refused {counts['refused']:>6}  crashes {counts['crashes']:>3}  ({counts['seconds']} s)"
        )
        for c in crashes:
            print("   ", c)
    total = {k: sum(r[k] for r in report.values()) for k in ("tried", "loaded", "refused", "crashes")}
    print(f"{'all readers':<22} tried {total['tried']:>6}  loaded {total['loaded']:>6}  refused {total['refused']:>6}  crashes {total['crashes']:>3}")
    out = ROOT / "benchmarks" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "fuzz.json").write_text(json.dumps({"machine": machine(), "examples": args.examples, "readers": report, "total": total}, indent=2))


if __name__ == "__main__":
    main()
