"""From measured rows to a choice: predicted full-size cost, and the settings to use.

Predictions are a linear extrapolation in pixel count: the seconds measured at the
reduced size times (full pixels / measured pixels), and for the whole job times the
number of frames. They leave out what does not scale with pixels (BVH builds, program
builds, per-tile and queueing costs) and assume one worker on this machine's device.

The error needs no extrapolation at equal samples per pixel: a pixel's AO sampling
error depends on its samples, not on how many pixels there are. Only the aliasing part
(primary rays missing detail, which a higher k reduces) changes with resolution: at a
reduced size more of the pixels straddle an edge, so the RMSE measured there is, if
anything, above the full-size one.

:func:`recommend` picks from the Pareto front:

* a budget (seconds per full-size frame): the lowest-RMSE point predicted within it;
* an error target: the fastest point whose RMSE is at most the target;
* neither: the budget is the predicted cost of the job's current settings.

When nothing meets the goal the closest point is still named (the fastest for a
budget, the most accurate for a target) with ``met`` false; the command writes its
report and then raises :class:`GoalNotMet`.
"""

from dataclasses import dataclass

from rayfarm.errors import RayfarmError


class GoalNotMet(RayfarmError):
    """No measured configuration meets the budget or error target (the report says so)."""

    exit_code = 1


@dataclass(frozen=True)
class Recommendation:
    """The chosen row, whether it meets the goal, and the goal itself."""

    index: int  # into the rows
    met: bool
    goal: str  # "budget" | "target-error" | "current-cost"
    limit: float  # seconds per frame for a budget, RMSE for a target


def pixel_ratio(full_width: int, full_height: int, width: int, height: int) -> float:
    """Full-size pixels per measured pixel: the factor seconds are extrapolated by."""
    return (full_width * full_height) / (width * height)


def add_predictions(rows, ratio: float, frames: int) -> None:
    """Set each row's predicted seconds per full-size frame and per whole job (in place)."""
    for row in rows:
        row["predicted_seconds_per_frame"] = row["seconds"] * ratio
        row["predicted_seconds_per_job"] = row["seconds"] * ratio * frames


def recommend(rows, front, budget=None, target=None, current=None) -> Recommendation:
    """The front point for ``budget`` (s/frame) or ``target`` (RMSE), else for the cost of
    row ``current`` (the job's own settings). ``front`` is fastest first."""
    if budget is not None and target is not None:
        raise ValueError("give a budget or a target error, not both")
    if target is not None:
        return _for_target(rows, front, target)
    if budget is not None:
        return _for_budget(rows, front, budget, "budget")
    return _for_budget(rows, front, rows[current]["predicted_seconds_per_frame"], "current-cost")


def _for_budget(rows, front, budget: float, goal: str) -> Recommendation:
    """Lowest RMSE within the budget; else the fastest point, unmet."""
    within = [i for i in front if rows[i]["predicted_seconds_per_frame"] <= budget]
    if within:
        return Recommendation(min(within, key=lambda i: rows[i]["rmse"]), True, goal, budget)
    return Recommendation(front[0], False, goal, budget)


def _for_target(rows, front, target: float) -> Recommendation:
    """Fastest point with RMSE ≤ target; else the most accurate point, unmet."""
    meeting = [i for i in front if rows[i]["rmse"] <= target]
    if meeting:
        return Recommendation(min(meeting, key=lambda i: rows[i]["predicted_seconds_per_frame"]), True,
                              "target-error", target)
    return Recommendation(min(front, key=lambda i: rows[i]["rmse"]), False, "target-error", target)


def describe(row) -> str:
    """``fibonacci, samples 16, supersampling 2``: a row's settings in words."""
    return f"{row['sampler']}, samples {row['samples']}, supersampling {row['supersampling']}"


def summary(rows, rec: Recommendation) -> str:
    """One sentence: what is recommended and why, or why nothing meets the goal."""
    row = rows[rec.index]
    cost = f"{row['predicted_seconds_per_frame']:.3g} s per frame, RMSE {row['rmse']:.4g}"
    if rec.goal == "target-error":
        if rec.met:
            return f"fastest with RMSE <= {rec.limit:g}: {describe(row)} ({cost})"
        return (f"no configuration meets --target-error {rec.limit:g}; the lowest RMSE measured is "
                f"{describe(row)} ({cost})")
    what = f"the budget of {rec.limit:.3g} s per frame" if rec.goal == "budget" else \
        f"the current settings' cost ({rec.limit:.3g} s per frame)"
    if rec.met:
        return f"lowest RMSE within {what}: {describe(row)} ({cost})"
    return f"no configuration fits {what}; the fastest measured is {describe(row)} ({cost})"
