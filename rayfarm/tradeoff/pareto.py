"""The Pareto front of (time, error) points: the lowest error for a given time.

A point is on the front when no other point is at least as fast and at least as
accurate while strictly better in one of the two. Of exact duplicates (equal time and
equal error) only the first, by index, is kept, so the front lists each trade-off once.
"""


def pareto_front(rows, time_key: str = "seconds", error_key: str = "rmse") -> list:
    """Indices into ``rows`` of the front, fastest first (so errors strictly decrease).

    A sweep in order of time: a point joins when its error is below every faster
    point's (ties in time are broken by error, then by index).
    """
    order = sorted(range(len(rows)), key=lambda i: (rows[i][time_key], rows[i][error_key], i))
    front, best = [], float("inf")
    for i in order:
        if rows[i][error_key] < best:
            front.append(i)
            best = rows[i][error_key]
    return front
