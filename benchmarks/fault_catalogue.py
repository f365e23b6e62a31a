"""Issue 18's fault catalogue as figures: every case of ``tests/fault_catalogue`` run once, a table per item
and the totals (cases, clear, silent, traceback, unclear, lost, hung) with the wall time:

    PYTHONPATH=. python benchmarks/fault_catalogue.py [--item N ...] [--fast] [--json out.json] [--verbose]

``--fast`` skips the slow cases (subprocesses, hangs, env rollouts); ``--json`` writes every case's outcome
and detail (for the docs); ``--verbose`` prints each case's detail under its row.
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time

import aed_rl
from tests.fault_catalogue import CASES, ITEMS, Outcome, Shared, run_case

OUTCOMES = [o.value for o in Outcome]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--item", type=int, action="append", help="only this item (repeatable)")
    parser.add_argument("--fast", action="store_true", help="skip the slow cases")
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--verbose", action="store_true", help="print each case's detail")
    args = parser.parse_args()
    cases = [c for c in CASES if (not args.item or c.item in args.item) and not (args.fast and c.slow)]
    print(f"aed_rl from {aed_rl.__file__}; {len(cases)} of {len(CASES)} cases")
    start = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory(prefix="fault_catalogue.") as root:
        shared = Shared(f"{root}/shared")
        for i, case in enumerate(cases):
            verdict, seconds = run_case(case, shared, f"{root}/{i}")
            print(f"[{i + 1}/{len(cases)}] {case.id}: {verdict.outcome.value} ({seconds:.1f} s)", file=sys.stderr,
                  flush=True)
            results.append({"id": case.id, "item": case.item, "what": case.what, "slow": case.slow,
                            "outcome": verdict.outcome.value, "detail": verdict.detail, "seconds": round(seconds, 2)})
    wall = time.perf_counter() - start
    for item in sorted({r["item"] for r in results}):
        rows = [r for r in results if r["item"] == item]
        print(f"\n## item {item}: {ITEMS[item]}\n\n| case | outcome | s |\n|---|---|---|")
        for r in rows:
            print(f"| {r['id']} | {r['outcome']} | {r['seconds']:.1f} |")
            if args.verbose:
                print(f"|   {r['detail'][:300]} | | |")
    totals = collections.Counter(r["outcome"] for r in results)
    per_item = {item: collections.Counter(r["outcome"] for r in results if r["item"] == item)
                for item in sorted({r["item"] for r in results})}
    print(f"\n| item | cases | {' | '.join(OUTCOMES)} |\n|---|---|{'---|' * len(OUTCOMES)}")
    for item, counts in per_item.items():
        print(f"| {item} | {sum(counts.values())} | {' | '.join(str(counts[o]) for o in OUTCOMES)} |")
    print(f"| **all** | **{len(results)}** | {' | '.join(f'**{totals[o]}**' for o in OUTCOMES)} |")
    print(f"\nwall time {wall:.0f} s (shared dataset and checkpoints included)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"aed_rl": aed_rl.__file__, "wall_seconds": round(wall, 1), "totals": dict(totals),
                       "cases": results}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
