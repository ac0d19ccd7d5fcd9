"""The Pareto front against its brute-force definition."""

import random

import pytest

from rayfarm.tradeoff.pareto import pareto_front


def brute_force_front(rows) -> set:
    """Indices no other row dominates (at least as fast and as accurate, better in one),
    keeping only the first of exact duplicates."""
    out = set()
    for i, a in enumerate(rows):
        dominated = any(
            b["seconds"] <= a["seconds"] and b["rmse"] <= a["rmse"]
            and (b["seconds"] < a["seconds"] or b["rmse"] < a["rmse"])
            for b in rows
        )
        duplicate = any(b["seconds"] == a["seconds"] and b["rmse"] == a["rmse"] for b in rows[:i])
        if not dominated and not duplicate:
            out.add(i)
    return out


def rows_of(points):
    return [{"seconds": s, "rmse": e} for s, e in points]


@pytest.mark.parametrize("seed", range(40))
def test_front_is_the_set_no_row_dominates(seed):
    rng = random.Random(seed)
    # small integer grids force ties in time, in error and exact duplicates
    points = [(rng.randint(1, 6), rng.randint(1, 6)) for _ in range(rng.randint(1, 25))]
    rows = rows_of(points)
    front = pareto_front(rows)
    assert set(front) == brute_force_front(rows)
    assert len(front) == len(set(front))


@pytest.mark.parametrize("seed", range(10))
def test_front_runs_fastest_first_with_falling_error(seed):
    rng = random.Random(1000 + seed)
    rows = rows_of((rng.random(), rng.random()) for _ in range(50))
    front = pareto_front(rows)
    seconds = [rows[i]["seconds"] for i in front]
    errors = [rows[i]["rmse"] for i in front]
    assert seconds == sorted(seconds)
    assert all(a > b for a, b in zip(errors, errors[1:]))


def test_hand_example():
    rows = rows_of([(1.0, 0.5), (2.0, 0.5), (2.0, 0.2), (3.0, 0.3), (0.5, 0.9), (4.0, 0.1), (1.0, 0.5)])
    # (2, .5) loses to (1, .5); (3, .3) to (2, .2); the second (1, .5) duplicates the first
    assert pareto_front(rows) == [4, 0, 2, 5]


def test_other_keys_and_empty():
    assert pareto_front([]) == []
    rows = [{"t": 2, "e": 1}, {"t": 1, "e": 2}, {"t": 3, "e": 3}]
    assert pareto_front(rows, "t", "e") == [1, 0]
