"""Frame-range parsing: the forms docs/jobs.md promises, and every malformed one."""

import pytest

from rayfarm.scene.frames import MAX_FRAME_NUMBER, MAX_FRAMES, parse_frames


@pytest.mark.parametrize(
    "value, expected",
    [
        ("1-48", list(range(1, 49))),
        ("1-48x2", [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31, 33, 35, 37, 39, 41, 43, 45, 47]),
        ("1-7x3", [1, 4, 7]),  # the end is included when the step lands on it
        ("1-8x3", [1, 4, 7]),
        ("0-0", [0]),
        ("5", [5]),
        (" 2 - 4 ", [2, 3, 4]),
        (7, [7]),
        ([9, 1, 5], [1, 5, 9]),
        ([0], [0]),
        (f"{MAX_FRAME_NUMBER}", [MAX_FRAME_NUMBER]),
    ],
)
def test_valid_forms(value, expected):
    assert parse_frames(value) == expected


@pytest.mark.parametrize(
    "value, fragment",
    [
        ("3-1", "ends before it starts"),
        ("1-10x0", "step must be at least 1"),
        ("a-b", "not a frame range"),
        ("1-", "not a frame range"),
        ("-1", "not a frame range"),
        ("1-4x", "not a frame range"),
        ("1,2,3", "not a frame range"),
        ("", "not a frame range"),
        ([], "empty"),
        ([1, 1, 2], "more than once"),
        ([1, 2.0], "integers only"),
        ([True], "integers only"),
        (True, "range string"),
        (1.5, "range string"),
        ({"a": 1}, "range string"),
        (-1, "0.."),
        ([3, -2], "0.."),
        (MAX_FRAME_NUMBER + 1, "0.."),
        (f"1-{MAX_FRAME_NUMBER + 1}", "MAX_FRAME_NUMBER"),
        (f"0-{MAX_FRAMES}", "MAX_FRAMES"),  # MAX_FRAMES + 1 frames
    ],
)
def test_invalid_forms(value, fragment):
    with pytest.raises(ValueError) as info:
        parse_frames(value)
    assert fragment in str(info.value)


def test_exactly_max_frames_is_allowed():
    assert len(parse_frames(f"1-{MAX_FRAMES}")) == MAX_FRAMES


def test_huge_range_is_rejected_without_building_it():
    # 10**15 frames would exhaust memory if the list were built before the check.
    with pytest.raises(ValueError):
        parse_frames("0-999999999999999")
