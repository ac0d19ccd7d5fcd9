"""The cases of the robustness suite (bench/bench_extremes.py writes docs/ROBUSTNESS.md).

Each module here is one group of cases with ``run(quick: bool) -> list[Row]``; it may
also write PNGs under docs/ (named ``robustness_*.png``) and list them in
``Row.figure_png``. The tests assert the same thresholds on smaller counts, through
the same functions where they can (no timings anywhere).
"""

from dataclasses import dataclass


@dataclass
class Row:
    """One line of the ROBUSTNESS table."""

    case: str  # what was measured, e.g. "watertight: icosphere, offset 1e6, camera outside, A"
    figure: str  # our number, e.g. "0 leaks / 1,000,000 rays"
    threshold: str  # the goal, e.g. "0 leaks"
    passed: bool
    embree: str = ""  # Embree's figure on the same rays, where one applies
    command: str = ""  # the command that produced it (default: the whole bench)
    notes: str = ""  # cause of a miss, or what the figure means
    figure_png: str = ""  # docs-relative PNG illustrating it, if any
