"""The link-quality window (dfls_ros/drivers/link_quality.py): frame loss from sequence numbers
over a sliding window, degraded above the limit, restored below 3/4 of it a window later."""

from __future__ import annotations

import random

import pytest

from dfls_ros.drivers.link_quality import FrameLossWindow

PERIOD = 0.05  # 20 Hz telemetry


def _feed(win: FrameLossWindow, rng: random.Random, t0: float, seconds: float, loss: float,
          seq0: int) -> tuple[float, int, list[tuple[float, str]]]:
    """Frames every PERIOD from t0 for ``seconds``, each lost with probability ``loss``; the
    watchdog polls after every period. Returns (t, next seq, [(t, event)])."""
    t, seq, events = t0, seq0, []
    while t < t0 + seconds:
        if rng.random() >= loss:
            win.add(t, seq)
        seq += 1
        t += PERIOD
        ev = win.update(t)
        if ev:
            events.append((round(t - t0, 2), ev))
    return t, seq, events


def test_ten_percent_loss_is_measured_and_never_degrades():
    win, rng = FrameLossWindow(2.0, 0.4), random.Random(1)
    t, _, events = _feed(win, rng, 0.0, 60.0, 0.10, 0)
    assert events == [] and not win.degraded
    assert 0.0 < win.loss(t) < 0.2


def test_sixty_percent_loss_degrades_and_recovery_needs_a_whole_good_window():
    win, rng = FrameLossWindow(2.0, 0.4), random.Random(2)
    t, seq, events = _feed(win, rng, 0.0, 5.0, 0.0, 0)
    assert events == []
    t, seq, events = _feed(win, rng, t, 4.0, 0.60, seq)
    assert [e for _, e in events] == ["degraded"] and events[0][0] <= 2.0, events
    assert win.degraded and win.degradations == 1 and win.loss(t) > 0.4
    t, seq, events = _feed(win, rng, t, 5.0, 0.0, seq)
    # restored once enough lossy frames left the window (at most 3/4 of the limit over it:
    # 60 % loss over the last 1 s of a 2 s window is 30 %), and a whole window after the
    # degradation, not before
    assert [e for _, e in events] == ["restored"] and 0.5 <= events[0][0] <= 2.5, events
    assert not win.degraded


def test_not_judged_before_a_whole_window_nor_on_too_few_frames():
    win = FrameLossWindow(2.0, 0.4)
    for i in range(30):  # 1.5 s of a new session, half its frames lost: not judged yet
        win.add(0.05 * i, 2 * i)
        assert win.update(0.05 * i) is None
    assert win.loss(1.5) is None and not win.degraded
    win.reset()
    win.add(10.0, 0)  # then a single frame in the window: nothing to judge
    win.add(12.05, 40)
    assert win.loss(12.1) is None and win.update(12.1) is None and not win.degraded


@pytest.mark.parametrize("loss", [0.75, 0.90])
def test_sparse_frames_of_heavy_loss_are_judged(loss):
    """Fewer frames than the window would hold still give the loss by their sequence span."""
    win, rng = FrameLossWindow(2.0, 0.4), random.Random(3)
    _, _, events = _feed(win, rng, 0.0, 6.0, loss, 0)  # lossy from the session's start
    assert [e for _, e in events][:1] == ["degraded"] and events[0][0] <= 3.0, events


def test_a_blackout_inside_the_window_counts_as_loss():
    win, rng = FrameLossWindow(2.0, 0.4), random.Random(4)
    t, seq, _ = _feed(win, rng, 0.0, 3.0, 0.0, 0)
    t, seq = t + 1.0, seq + 20  # 1 s without frames
    t, seq, events = _feed(win, rng, t, 4.0, 0.0, seq)
    assert [e for _, e in events] == ["degraded", "restored"], events


def test_duplicates_count_once():
    win = FrameLossWindow(2.0, 0.4)
    for i in range(50):  # every frame twice (a duplicating link): no loss, not a 50 % gain
        win.add(0.05 * i, i)
        win.add(0.05 * i + 0.001, i)
    assert win.loss(2.5) == 0.0


def test_a_new_session_starts_the_window_anew():
    win = FrameLossWindow(2.0, 0.4)
    for i in range(50):
        win.add(0.05 * i, 1000 + 3 * i)  # two in three lost
    assert win.loss(2.5) > 0.6
    win.reset()
    for i in range(50):
        win.add(2.5 + 0.05 * i, i)
    assert win.loss(4.3) is None  # not a whole window of the new session yet
    assert win.loss(5.0) == 0.0


@pytest.mark.parametrize("window, limit", [(0.0, 0.3), (2.0, 0.0), (2.0, 1.0)])
def test_bad_settings_are_refused(window, limit):
    with pytest.raises(ValueError, match="max_loss"):
        FrameLossWindow(window, limit)
