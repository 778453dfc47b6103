"""Lost frames from sequence numbers: the streaming counter and the batch count agree, and both
count what was really dropped, late frames and restarts included."""

import numpy as np
import pytest

from kite import sequence


def arrivals(seed: int) -> tuple[list[int], int, int]:
    """(numbers in arrival order, frames sent, frames dropped): a worker that sends runs of
    frames numbered from 0, drops some, delivers a few one place late, and restarts."""
    rng = np.random.default_rng(seed)
    out, sent, dropped = [], 0, 0
    for _ in range(rng.integers(1, 4)):  # runs
        n = int(rng.integers(20, 200))
        kept = [s for s in range(n) if rng.random() > 0.1 or s in (0, n - 1)]  # ends kept: expected is known
        dropped += n - len(kept)
        sent += n
        for i in range(1, len(kept) - 1):
            if rng.random() < 0.05 and kept[i + 1] == kept[i] + 1:
                kept[i], kept[i + 1] = kept[i + 1], kept[i]  # one arrives after its successor
        out += kept
    return out, sent, dropped


@pytest.mark.parametrize("seed", range(30))
def test_the_counter_and_the_count_agree_with_what_was_dropped(seed):
    seqs, sent, dropped = arrivals(seed)
    batch = sequence.count(seqs)
    counter = sequence.Sequence()
    for s in seqs:
        counter.add(s)
    assert batch.lost == dropped and batch.expected == sent
    assert counter.loss == batch
    assert counter.runs == len(sequence.runs(seqs))


def test_a_late_frame_is_not_lost_and_says_so():
    counter = sequence.Sequence()
    assert [counter.add(s) for s in (0, 1, 3, 2, 4)] == [True, True, True, False, True]
    assert counter.lost == 0 and counter.received == 5 and counter.runs == 1


def test_a_restart_begins_a_new_run_and_its_numbers_are_not_a_loss():
    counter = sequence.Sequence()
    for s in [*range(50), *range(10)]:
        counter.add(s)
    assert counter.runs == 2 and counter.lost == 0
    assert sequence.count([*range(50), *range(10)]) == sequence.Loss(60, 60)
    assert [len(r) for r in sequence.runs([*range(50), *range(10)])] == [50, 10]


def test_a_new_worker_is_a_new_run_even_when_its_numbers_go_on():
    counter = sequence.Sequence()
    for s in range(5):
        counter.add(s)
    counter.add(9, new_run=True)
    assert counter.runs == 2 and counter.lost == 0


def test_nothing_expected_is_no_fraction():
    assert sequence.count([]) == sequence.Loss(0, 0) and sequence.count([]).fraction is None
    assert sequence.count([0, 1, 3]).fraction == pytest.approx(0.25)
