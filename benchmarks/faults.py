"""Run the fault catalogue of issue 13 (tests/fault_cases.py) and count the outcomes by class.

    PYTHONPATH=. python benchmarks/faults.py            # table of every case, then the counts
    PYTHONPATH=. python benchmarks/faults.py -k render  # only cases whose name contains "render"

Classes (tests/fault_cases.py): clean refusal (the expected exit status and a message
naming the culprit, or the specified skip-and-report), traceback, silent acceptance,
hang, data lost (user files changed, temporary files or child processes left), outside
access (a file outside the given folders opened), unclear refusal (non-zero, but the
message does not name the culprit). The target is zero in every class but the first.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
if "--tree" in sys.argv:  # judge another checkout (e.g. before issue 13) with this catalogue
    _tree = Path(sys.argv[sys.argv.index("--tree") + 1]).resolve()
    sys.path.insert(0, str(_tree))
    sys.path.insert(1, str(_tree / "tests"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import fault_cases as F  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-k", default="", help="only cases whose name contains this text")
    ap.add_argument("--tree", help="run the cases against the kpn_core/sfm_labels of this checkout instead")
    args = ap.parse_args()
    import logging

    logging.disable(logging.WARNING)  # the cases' expected warnings are not the output
    root = Path(tempfile.mkdtemp(prefix="kpn-faults-"))  # each case's folder is removed after it
    counts: Counter = Counter()
    t0 = time.perf_counter()
    print("| # | case | outcome | seconds | message / detail |")
    print("| --- | --- | --- | --- | --- |")
    for i, (number, name, fn) in enumerate(F.CASES):
        if args.k and args.k not in name:
            continue
        t = time.perf_counter()
        outcome = F.run_case(fn, root / f"case{i:02d}")
        counts[outcome.klass] += 1
        detail = outcome.detail.replace("|", "\\|").replace(str(root), "TMP")[:150]
        print(f"| {number} | {name} | {outcome.klass} | {time.perf_counter() - t:.1f} | {detail} |", flush=True)
    shutil.rmtree(root, ignore_errors=True)
    total = sum(counts.values())
    load = os.getloadavg()[0]
    print(f"\n{total} cases in {time.perf_counter() - t0:.0f} s (load {load:.1f} on {os.cpu_count()} cores)")
    for klass in F.CLASSES:
        print(f"  {klass:18s} {counts.get(klass, 0)}")
    if counts.get("not applicable"):  # the catalogue run against an older tree (--tree)
        print(f"  {'not applicable':18s} {counts['not applicable']}")
    return 0 if counts.get("clean refusal", 0) == total else 1


if __name__ == "__main__":
    sys.exit(main())
