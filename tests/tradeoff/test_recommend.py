"""Predictions and the choice for a budget, an error target, or the current cost."""

import random

import pytest

from rayfarm.tradeoff.pareto import pareto_front
from rayfarm.tradeoff.recommend import add_predictions, pixel_ratio, recommend, summary


def random_rows(seed, n=30):
    rng = random.Random(seed)
    rows = [dict(sampler="s", samples=i, supersampling=1, seconds=rng.uniform(0.01, 1.0),
                 rmse=rng.uniform(0.01, 0.5)) for i in range(n)]
    add_predictions(rows, 16.0, 10)
    return rows


def test_predictions_scale_with_pixels_and_frames():
    assert pixel_ratio(400, 400, 100, 100) == 16.0
    assert pixel_ratio(640, 360, 160, 90) == 16.0
    rows = [dict(seconds=0.5)]
    add_predictions(rows, pixel_ratio(640, 360, 160, 90), 48)
    assert rows[0]["predicted_seconds_per_frame"] == pytest.approx(8.0)
    assert rows[0]["predicted_seconds_per_job"] == pytest.approx(384.0)


@pytest.mark.parametrize("seed", range(20))
def test_target_picks_the_fastest_row_meeting_it(seed):
    rows = random_rows(seed)
    target = random.Random(seed).uniform(0.02, 0.3)
    rec = recommend(rows, pareto_front(rows), target=target)
    meeting = [r for r in rows if r["rmse"] <= target]  # over every row, not just the front
    assert rec.met == bool(meeting)
    if meeting:
        assert rows[rec.index]["seconds"] == min(r["seconds"] for r in meeting)
        assert rows[rec.index]["rmse"] <= target
    else:
        assert rows[rec.index]["rmse"] == min(r["rmse"] for r in rows)


@pytest.mark.parametrize("seed", range(20))
def test_budget_picks_the_most_accurate_row_within_it(seed):
    rows = random_rows(seed)
    budget = random.Random(seed).uniform(0.1, 16.0)
    rec = recommend(rows, pareto_front(rows), budget=budget)
    within = [r for r in rows if r["predicted_seconds_per_frame"] <= budget]
    assert rec.met == bool(within)
    if within:
        assert rows[rec.index]["rmse"] == min(r["rmse"] for r in within)
    else:
        assert rows[rec.index]["seconds"] == min(r["seconds"] for r in rows)


@pytest.mark.parametrize("seed", range(10))
def test_no_goal_is_never_worse_than_the_current_settings(seed):
    rows = random_rows(seed)
    current = seed % len(rows)
    rec = recommend(rows, pareto_front(rows), current=current)
    assert rec.met and rec.goal == "current-cost"
    assert rows[rec.index]["seconds"] <= rows[current]["seconds"]
    assert rows[rec.index]["rmse"] <= rows[current]["rmse"]


def test_budget_and_target_together_are_refused():
    rows = random_rows(0)
    with pytest.raises(ValueError):
        recommend(rows, pareto_front(rows), budget=1.0, target=0.1)


def test_unmet_summary_says_so():
    rows = random_rows(3)
    rec = recommend(rows, pareto_front(rows), target=1e-9)
    assert not rec.met
    assert "no configuration meets --target-error" in summary(rows, rec)
