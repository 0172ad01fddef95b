"""`conquer report DIR [DIR ...] [--out DIR] [--json]`: tables and figures of stream runs.

Each DIR is a run directory holding summary.json (written by `conquer stream`) or a directory of such runs; runs
of the same method are aggregated over seeds (mean +- sample std). `register(subparsers)` adds the command to the
`conquer` parser; `run(args)` executes it (matplotlib is imported only there).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "report", help="main-results and per-task tables, growth curves, bar chart and skill map of stream runs",
        description="Markdown + CSV tables (Final SR, FWT, BWT per method; Conquer paired with each method over "
                    "shared seeds, with a paired t-test; per-task final SR) and PNG figures "
                    "(growth curves, final-SR bars, 2-D PCA map of skill descriptors and queries) of one or more "
                    "`conquer stream` runs. Runs of one method are aggregated over seeds (mean ± sample std).")
    p.add_argument("dirs", nargs="+", metavar="DIR",
                   help="run directory with summary.json, or a directory of run directories")
    p.add_argument("--out", default="report", help="output directory (default: ./report)")
    p.add_argument("--json", action="store_true", help="print the aggregated metrics as JSON")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from .report import write_report

    res = write_report([Path(d) for d in args.dirs], Path(args.out))
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(Path(res["files"]["main_results.md"]).read_text())
    if "paired.md" in res["files"]:
        print(Path(res["files"]["paired.md"]).read_text())
    print(Path(res["files"]["per_task_final_sr.md"]).read_text())
    for n in res["notes"]:
        print(f"note: {n}")
    print("wrote: " + ", ".join(sorted(res["files"])) + f" in {args.out}")
    return 0
