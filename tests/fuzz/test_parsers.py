"""Every parser, fuzzed: a few hundred inputs each, only its documented error, no hang.

The same targets, mutations and judgement as ``bench/bench_extremes.py --only fuzz``
(10^5 inputs each there). Hypothesis drives the random source (``st.randoms``), so a
failure shrinks to a short list of mutation choices and is replayed deterministically
(``derandomize=True``). Each input runs under the bench's watchdog: slower than
``fuzz.HANG_S`` is a hang.
"""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from extremes import fuzz

TARGETS = {make.__name__.removesuffix("_target"): make for make in fuzz.TARGETS}
FUZZ = settings(max_examples=150, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module", params=list(TARGETS))
def target(request):
    made = TARGETS[request.param]()
    with fuzz.quiet_logs():
        yield made
    if made.cleanup:
        made.cleanup()


def _judge(target, data: bytes) -> None:
    outcome = fuzz.run_one(target, data)
    assert outcome.kind in ("accepted", "rejected"), \
        f"{target.name}: {outcome.kind}: {outcome.detail} on {data[:300]!r}"


def test_seeds_are_accepted(target):
    """The valid inputs every mutation starts from parse (else the fuzzing starts from nothing)."""
    for data in target.seeds:
        outcome = fuzz.run_one(target, data)
        assert outcome.kind == "accepted", (outcome, data[:200])


@FUZZ
@given(rng=st.randoms(use_true_random=False))
def test_mutated_and_generated_inputs(target, rng):
    """Seeds mutated byte-wise and structure-aware, and inputs from scratch (the bench's mix)."""
    _judge(target, target.make_input(rng))


@FUZZ
@given(data=st.binary(max_size=512))
def test_arbitrary_bytes(target, data):
    _judge(target, data)


@FUZZ
@given(rng=st.randoms(use_true_random=False), cut=st.integers(0, 10**6))
def test_truncated_seeds(target, rng, cut):
    """Every prefix of a valid input (a write cut short)."""
    seed = rng.choice(target.seeds)
    _judge(target, seed[: cut % (len(seed) + 1)])


def test_fuzz_counts_outcomes():
    """The bench's driver: seeds first, every input counted once, the slowest recorded."""
    target = TARGETS["tile"]()
    figure = fuzz.fuzz(target, 60, seed=1)
    assert figure.inputs == 60 == figure.accepted + figure.rejected + figure.unexpected + figure.hangs
    assert figure.accepted >= len(target.seeds) and figure.slowest_s > 0
    assert (figure.unexpected, figure.hangs) == (0, 0), figure.first_unexpected


def test_watchdog_stops_a_python_loop(monkeypatch):
    """An input that never returns is stopped and counted as a hang, not waited for."""
    monkeypatch.setattr(fuzz, "WATCHDOG_S", 0.05)

    def forever(data):
        while True:
            pass

    target = fuzz.Target("loop", "loop", (ValueError,), [b""], forever, lambda r: None)
    outcome = fuzz.run_one(target, b"x")
    assert outcome.kind == "hang" and 0.05 <= outcome.seconds < 1.0


def test_undocumented_error_and_insane_result_are_unexpected():
    def raises(data):
        raise KeyError(data)

    target = fuzz.Target("k", "k", (ValueError,), [b""], raises, lambda r: None)
    assert fuzz.run_one(target, b"x").detail.startswith("KeyError")
    target = fuzz.Target("s", "s", (ValueError,), [b""], lambda d: d, lambda r: "not sane")
    assert fuzz.run_one(target, b"x").kind == "unexpected"
