"""What every benchmark script shares: the machine line and the BENCHMARKS.md section writer."""

import os
import pathlib
import platform

REPO = pathlib.Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
BENCHMARKS = DOCS / "BENCHMARKS.md"


def cpu_model() -> str:
    """The CPU model line of /proc/cpuinfo (platform's guess elsewhere)."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine() -> str:
    """nproc and the CPU model, for the tables."""
    return f"nproc {len(os.sched_getaffinity(0))}, {cpu_model()}"


def write_section(heading: str, text: str, keep_from: str | None = None) -> None:
    """Replace the body of ``## heading`` in docs/BENCHMARKS.md, leaving other sections.

    ``keep_from`` names a sub-heading (e.g. hand-written notes) inside the section whose
    text, to the section's end, is kept below the new body.
    """
    doc = BENCHMARKS.read_text() if BENCHMARKS.exists() else "# rayfarm benchmarks\n"
    head = f"## {heading}\n"
    if head not in doc:
        doc = doc.rstrip("\n") + "\n\n" + head
    start = doc.index(head) + len(head)
    nxt = doc.find("\n## ", start)
    end = nxt if nxt >= 0 else len(doc)
    kept = ""
    if keep_from:
        at = doc.find(keep_from, start, end)
        if at >= 0:
            kept = "\n" + doc[at:end].strip("\n") + "\n"
    rest = doc[end:] if nxt >= 0 else "\n"
    BENCHMARKS.write_text(doc[:start] + "\n" + text.strip("\n") + "\n" + kept + rest)
