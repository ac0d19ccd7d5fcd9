"""Frame ranges: the ``[job].frames`` value of a job spec, parsed into frame numbers.

Accepted forms (see docs/jobs.md):

- ``"1-48"``: every frame from 1 to 48 inclusive;
- ``"1-48x2"``: the same with a step, here 1, 3, ..., 47 (the end is included only when
  the step lands on it);
- ``"7"`` or ``7``: one frame;
- ``[1, 5, 9]``: exactly these frames, in any order, each at most once.

Frame numbers are integers in ``0..MAX_FRAME_NUMBER`` and a job has at most
``MAX_FRAMES`` of them. The result is sorted ascending.
"""

import re

MAX_FRAME_NUMBER = 9_999_999  # fits frame_{frame:07d}; anything larger is a typo
MAX_FRAMES = 100_000  # frames per job

_RANGE = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*(?:x\s*(\d+)\s*)?)?$")


def parse_frames(value) -> list:
    """Frame numbers of a ``frames`` value, sorted; ``ValueError`` says what is wrong."""
    if isinstance(value, bool):
        raise ValueError(f"must be a range string like \"1-48\" or a list of integers, not {value!r}")
    if isinstance(value, int):
        frames = [value]
    elif isinstance(value, str):
        frames = _parse_range(value)
    elif isinstance(value, list):
        frames = _parse_list(value)
    else:
        raise ValueError(f"must be a range string like \"1-48\" or a list of integers, not {type(value).__name__}")
    _check_numbers(frames)
    return sorted(frames)


def _parse_range(text: str) -> list:
    """Frames of ``"A"``, ``"A-B"`` or ``"A-BxS"``."""
    match = _RANGE.match(text)
    if not match:
        raise ValueError(f"{text!r} is not a frame range; write \"1-48\", \"1-48x2\" or a list [1, 5, 9]")
    start = int(match.group(1))
    end = int(match.group(2)) if match.group(2) is not None else start
    step = int(match.group(3)) if match.group(3) is not None else 1
    if step < 1:
        raise ValueError(f"{text!r}: the step must be at least 1")
    if end < start:
        raise ValueError(f"{text!r}: the range ends before it starts ({end} < {start})")
    if end > MAX_FRAME_NUMBER:  # checked before building the list, so "1-99999999999" is cheap
        raise ValueError(f"{text!r}: frame numbers go up to {MAX_FRAME_NUMBER} (MAX_FRAME_NUMBER)")
    count = (end - start) // step + 1
    if count > MAX_FRAMES:
        raise ValueError(f"{text!r} has {count} frames; a job has at most {MAX_FRAMES} (MAX_FRAMES)")
    return list(range(start, end + 1, step))


def _parse_list(items: list) -> list:
    """Frames of an explicit list: integers, each once."""
    if not items:
        raise ValueError("the frame list is empty")
    bad = [x for x in items if isinstance(x, bool) or not isinstance(x, int)]
    if bad:
        raise ValueError(f"the frame list must hold integers only, found {bad[0]!r}")
    seen, dupes = set(), []
    for x in items:
        if x in seen and x not in dupes:
            dupes.append(x)
        seen.add(x)
    if dupes:
        raise ValueError(f"frames listed more than once: {dupes}")
    if len(items) > MAX_FRAMES:
        raise ValueError(f"{len(items)} frames; a job has at most {MAX_FRAMES} (MAX_FRAMES)")
    return list(items)


def _check_numbers(frames: list) -> None:
    """Every frame number within ``0..MAX_FRAME_NUMBER``."""
    out = [f for f in frames if not 0 <= f <= MAX_FRAME_NUMBER]
    if out:
        raise ValueError(f"frame numbers must be in 0..{MAX_FRAME_NUMBER}, found {out[0]}")
