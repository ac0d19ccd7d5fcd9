"""The robustness suite: where the renderer holds and where it breaks, into docs/ROBUSTNESS.md.

Runs every case group of ``bench/extremes/`` (watertightness, self-intersection and
contact, edges and vertices, degenerate geometry, accumulation, size limits,
fuzzing) and writes one table: case, figure, threshold, pass/fail, Embree's figure
beside ours where one applies, and the command. A group that cannot run here (no
../shared, no embreex) reports that in its rows rather than being left out.

Usage: .venv/bin/python bench/bench_extremes.py [--quick] [--only NAME ...] [--no-write]
(``--quick``: small counts, a smoke run; prints the table, writes nothing.)
"""

import argparse
import datetime
import importlib
import pathlib
import sys
import time
import traceback

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from common import DOCS, machine  # noqa: E402
from extremes import Row  # noqa: E402

GROUPS = ("watertight", "contact", "edges", "degenerate", "accumulation", "size", "fuzz")
ROBUSTNESS = DOCS / "ROBUSTNESS.md"
COMMAND = ".venv/bin/python bench/bench_extremes.py"


def run_group(name: str, quick: bool) -> tuple:
    """(rows, seconds) of one group; a group that crashes is one failed row saying so."""
    t0 = time.perf_counter()
    try:
        module = importlib.import_module(f"extremes.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"extremes.{name}":
            return [Row(f"{name}: not written yet", "-", "-", False)], 0.0
        raise
    try:
        rows = module.run(quick)
    except Exception as exc:  # a crash is a finding: report it, run the other groups
        traceback.print_exc()
        rows = [Row(f"{name}: the group crashed", f"{type(exc).__name__}: {exc}", "runs", False)]
    return rows, time.perf_counter() - t0


def cell(text: str) -> str:
    """Markdown-table-safe text."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown(results: list, quick: bool) -> str:
    """The whole docs/ROBUSTNESS.md."""
    lines = [
        "# Robustness at the extremes",
        "",
        f"Written by `{COMMAND}{' --quick' if quick else ''}` on {datetime.date.today().isoformat()}, "
        f"{machine()}, PoCL CPU device. The tests under `tests/` assert the same thresholds on smaller counts. "
        "Each row names the command that produced it; rows without one come from the whole bench.",
        "",
        "| case | figure | threshold | pass | Embree | command | notes |",
        "|---|---|---|---|---|---|---|",
    ]
    pngs = []
    for name, rows, seconds in results:
        for r in rows:
            mark = "pass" if r.passed else "**FAIL**"
            lines.append(f"| {cell(r.case)} | {cell(r.figure)} | {cell(r.threshold)} | {mark} | {cell(r.embree)} | "
                         f"{cell(r.command or '')} | {cell(r.notes)} |")
            if r.figure_png:
                pngs.append((r.case, r.figure_png))
    failed = [r for _, rows, _ in results for r in rows if not r.passed]
    total = sum(len(rows) for _, rows, _ in results)
    lines += ["", f"{total - len(failed)} of {total} rows pass."]
    if pngs:
        lines += ["", "## Figures", ""]
        seen = set()
        for case, png in pngs:
            if png not in seen:
                seen.add(png)
                lines.append(f"![{cell(case)}]({png})")
    lines += ["", "## Time per group", ""] + [f"- {n}: {s:.0f} s" for n, _, s in results]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="+", choices=GROUPS)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    results = []
    for name in args.only or GROUPS:
        rows, seconds = run_group(name, args.quick)
        results.append((name, rows, seconds))
        print(f"{name}: {sum(r.passed for r in rows)}/{len(rows)} pass in {seconds:.0f} s", file=sys.stderr)
    text = markdown(results, args.quick)
    print(text)
    if not (args.quick or args.no_write or args.only):
        ROBUSTNESS.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
