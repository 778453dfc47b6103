"""The throttle sends at most rate_hz a second and never loses the last value offered."""

from viewer.throttle import Throttle


def make(rate=20.0):
    sent = []
    return Throttle(rate, sent.append), sent


def test_first_value_goes_at_once():
    throttle, sent = make()
    assert throttle.offer("a", 0.0)
    assert sent == ["a"]


def test_values_within_the_interval_are_kept_and_only_the_last_is_sent():
    throttle, sent = make(20.0)
    throttle.offer("a", 0.0)
    assert not throttle.offer("b", 0.01)
    assert not throttle.offer("c", 0.02)
    assert not throttle.poll(0.04)  # not yet 50 ms since "a"
    assert throttle.poll(0.05)
    assert sent == ["a", "c"]
    assert not throttle.pending


def test_a_drag_at_60_hz_is_sent_at_20_hz_and_ends_on_the_final_pose():
    throttle, sent = make(20.0)
    t = 0.0
    for i in range(60):  # one second of drag updates at 60 Hz, polled at 60 Hz
        throttle.offer(i, t)
        throttle.poll(t)
        t += 1 / 60
    for _ in range(6):  # the hand stopped; the loop keeps polling
        throttle.poll(t)
        t += 1 / 60
    assert sent[-1] == 59
    gaps = [b - a for a, b in zip(sent, sent[1:], strict=False)]
    assert 18 <= len(sent) <= 22
    assert min(gaps) >= 3  # 60 Hz offers, >= 50 ms apart


def test_nothing_pending_sends_nothing():
    throttle, sent = make()
    assert not throttle.poll(10.0)
    assert sent == []
