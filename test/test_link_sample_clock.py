"""The driver stamps each device sample with its sample instant, not its arrival
(dfls_ros/drivers/sample_clock.py): the link's jitter must not reach the stamp."""

from __future__ import annotations

import queue
import random

import pytest
from test_link_security import K1, TEL, ManualClock, UdpDevice

from dfls_ros.drivers.link_auth import KeyRing, write_key_file
from dfls_ros.drivers.protocol import FrameType
from dfls_ros.drivers.sample_clock import SampleClock

MS = 1_000_000


def test_stamp_is_the_send_instant_plus_the_smallest_delay_seen():
    """Another host's clock (offset 123 s) and 0.3-20 ms of jitter: the sample instant is the
    send time on the receiver's clock plus the smallest delay so far, never later than the
    arrival; a faster sender clock (100 ppm) costs at most window x drift."""
    rng = random.Random(4)
    sc = SampleClock(window_s=10.0)
    offset, floor = 123_000 * MS, 300_000  # receiver - sender clock; the link's smallest delay
    best = None
    for k in range(400):  # 20 s of 20 Hz frames
        sent = 5_000 * MS + k * 50 * MS
        jitter = int(rng.uniform(0, 20) * MS) if k % 7 != 3 else 0  # the floor now and then
        delay = floor + jitter
        arrival = sent + offset + delay
        best = delay if best is None else min(best, delay)
        sample = arrival - sc.excess_ns(sent, arrival)
        assert sample == sent + offset + best  # exact: the jitter is taken off
        assert sample <= arrival
    assert sc.offset_ns == offset + floor
    drift = SampleClock(window_s=10.0)
    for k in range(400):
        sent = k * 50 * MS
        arrival = int(sent * (1 - 100e-6)) + offset + floor  # the sender runs 100 ppm fast
        err = arrival - drift.excess_ns(sent, arrival) - arrival
        assert -10.0 * 100e-6 * 1e9 <= err <= 0


def test_a_stalled_receiver_keeps_the_samples_instants_in_order():
    """Frames queued behind a 1.5 s stall of the receiver: each keeps its own instant (old:
    stale for the controller), in order; none is restamped at its arrival."""
    sc = SampleClock(window_s=10.0)
    stamps = []
    for k in range(60):
        sent = k * 50 * MS
        arrival = sent + 1 * MS if k < 30 else 30 * 50 * MS + 1_500 * MS + (k - 30) * MS
        stamps.append(arrival - sc.excess_ns(sent, arrival))
    assert stamps == [k * 50 * MS + 1 * MS for k in range(60)]
    assert sc.max_excess_seen_ns == 1_499 * MS  # 1.5 s late, 1 ms the floor
    with pytest.raises(ValueError):
        SampleClock(window_s=0.0)


def test_driver_link_gives_each_telemetry_frame_its_sample_instant(tmp_path):
    """DeviceLink over real UDP, the device on its own clock: the instant the driver stamps a
    frame with is the frame's t_ns on the host clock plus the smallest delay, whatever each
    frame's delay; a new session (device restart) starts the estimate anew."""
    from dfls_ros.drivers.bench_driver import DeviceLink, DriverParams

    host, devclk = ManualClock(), ManualClock()
    dev = UdpDevice(KeyRing({1: K1}, 1), devclk)
    hkey = write_key_file(tmp_path / "host.key", {1: K1})
    got: queue.Queue = queue.Queue()
    holder: list[DeviceLink] = []
    link = DeviceLink(DriverParams(device_port=dev.port, local_port=0), lambda f: got.put(
        (f, holder[0].last_sample_ns)), lambda f: None, KeyRing.load(hkey), clock_ns=host)
    holder.append(link)
    dev.to = ("127.0.0.1", link.local_port)
    offset = 777 * MS
    try:
        link.maintain()
        dev.handshake()
        best = None
        for k, delay_ms in enumerate((7.0, 2.5, 19.0, 0.4, 11.0, 0.4, 16.0)):
            devclk.t = 2_000 * MS + k * 50 * MS
            delay = int(delay_ms * MS)
            host.t = devclk.t + offset + delay  # the receiver's clock when the frame arrives
            best = delay if best is None else min(best, delay)
            dev.send(FrameType.TELEMETRY, TEL)
            frame, sample_ns = got.get(timeout=5)
            assert frame.t_ns == devclk.t
            assert sample_ns == devclk.t + offset + best, (k, sample_ns - devclk.t - offset)
        assert link.sample_clock.last_excess_ns == 16 * MS - best
        # the device restarts (new session, its clock 0.4 s behind: less than a jump): the
        # first frame is its own reference, not 0.4 s of excess delay
        host.t += 1_100 * MS
        link.maintain()
        dev.handshake()
        devclk.t -= 400 * MS
        host.t = devclk.t + offset + 400 * MS + 5 * MS
        dev.send(FrameType.TELEMETRY, TEL)
        frame, sample_ns = got.get(timeout=5)
        assert sample_ns == host.t and link.sample_clock.last_excess_ns == 0
    finally:
        link.close()
        dev.sock.close()


def _device_stream(rng, phase_ns, n, loss=0.1, jitter_ms=20.0, late=0.02, start=0):
    """(stamp, arrival) of a 20 Hz device stream as the controller sees it: device stamps
    (the sample instant, +/-0.3 ms), a delay of 1 ms + 0-jitter_ms, now and then a frame held
    back 60 ms (reordered, not overtaken), lost frames missing."""
    for k in range(start, start + n):
        if rng.random() < loss:
            continue
        stamp = phase_ns + k * 50 * MS + int(rng.uniform(-0.3, 0.3) * MS)
        delay = MS + int(rng.uniform(0, jitter_ms) * MS) + (60 * MS if rng.random() < late else 0)
        yield stamp, stamp + delay


def test_sample_grid_deadline_is_the_expected_sample_plus_the_measured_delay():
    """Phase 17 ms on a 50 ms grid, 0-20 ms jitter: the first sample at or after an instant is
    overdue 17 ms + the delay's p95 (~20 ms) + the stamps' residual after it; the 60 ms
    outliers (2 %) rarely move it (p95 of the last 64); unknown (None) before
    ``min_samples``."""
    from dfls_ros.drivers.sample_clock import SampleGrid

    rng = random.Random(7)
    g = SampleGrid()
    got = []
    for i, (stamp, arrival) in enumerate(_device_stream(rng, 17 * MS, 400)):
        g.observe(stamp, arrival)
        tick = (arrival // (100 * MS) + 1) * 100 * MS
        d = g.deadline_ns(tick)
        if i < 10:
            assert d is None  # fewer than min_samples stamps
        elif i >= 64:  # a whole window
            got.append((d - tick) / MS)
    # never before the jitter's bulk; in most periods right after it (a clump of 5 outliers
    # in one window, as here at 300-350, puts it later: the fixed wait caps it in the node)
    ok = sum(17 + 17 <= x <= 17 + 21 + 1 for x in got)
    assert len(got) > 250 and min(got) >= 17 + 17 and ok > 0.8 * len(got), (min(got), ok)
    # an instant just after a sample (within the residual): that sample is the one expected
    t = 20 * 1000 * MS + 17 * MS + MS // 10
    assert g.deadline_ns(t) - t < 25 * MS


def test_sample_grid_is_unknown_for_jittered_stamps_and_follows_a_restarted_device():
    """Arrival stamps (0-20 ms of jitter in the stamp) are no grid: no deadline, the caller
    keeps its fixed wait. A device restart (new phase): the first stamps off the grid are set
    aside (the old grid holds), the third in a row restarts the window with them; after
    ``min_samples`` the deadline follows the new phase. A stream that
    loses no sample gets no deadline."""
    from dfls_ros.drivers.sample_clock import SampleDeadlines, SampleGrid

    rng = random.Random(8)
    g = SampleGrid()
    for k in range(200):
        arrival = 17 * MS + k * 50 * MS + int(rng.uniform(0, 20) * MS)
        g.observe(arrival, arrival + MS)
        assert g.deadline_ns(arrival + 10 * MS) is None
    g = SampleGrid()
    for stamp, arrival in _device_stream(rng, 17 * MS, 100, late=0.0):
        g.observe(stamp, arrival)
        g.deadline_ns(arrival)
    assert g.deadline_ns(10 * 1000 * MS) is not None and g.restarts == 0
    after = []
    for stamp, arrival in _device_stream(rng, 42 * MS, 100, start=200, late=0.0):
        g.observe(stamp, arrival)
        after.append(g.deadline_ns(arrival))
    assert g.restarts == 1 and None not in after[:2] and after[2] is None
    assert g.off_grid == 3
    t = 20 * 1000 * MS
    assert 42 + 15 <= (g.deadline_ns(t) - t) / MS <= 42 + 21 + 1
    # a period needs every stream: the latest deadline, none while one stream is unknown
    sd = SampleDeadlines(("a", "b"))
    for stamp, arrival in _device_stream(rng, 17 * MS, 100, late=0.0):
        sd.observe("a", stamp, arrival)
        sd.observe("b", stamp, arrival + 5 * MS)
        sd.observe("c", stamp, arrival)  # not one of its streams: ignored
    t = 5 * 1000 * MS
    assert sd.deadline_ns(t) == sd.grids["b"].deadline_ns(t) > sd.grids["a"].deadline_ns(t)
    sd.grids["a"] = SampleGrid()
    assert sd.deadline_ns(t) is None and not sd.known()
    # a stream that loses nothing (DDS on one host, the simulated bench): a known grid to
    # align to, but no early deadline (a late sample is only late: it is waited for)
    g = SampleGrid()
    for stamp, arrival in _device_stream(rng, 17 * MS, 100, loss=0.0, late=0.0):
        g.observe(stamp, arrival)
    assert g.fit() is not None and g.lost == 0 and g.deadline_ns(t) is None
    for j in range(2, 2 + g.refit):  # one sample missing: deadlines from the next refit on
        g.observe(stamp + j * 50 * MS, stamp + j * 50 * MS + MS)
    assert g.fit() is not None and g.lost == 1 and g.deadline_ns(t) is not None


def test_an_off_grid_stamp_leaves_the_grid_known():
    """A device tick delayed 5.5 ms under load (one stamp, then two in a row) on a known grid
    with 10 % loss: set aside and counted, the grid stays known for every sample and the
    deadline stays that of the grid (no restart). An outlier taken in before the first fit
    costs ``min_samples`` stamps (the window trimmed to the newest), not the whole window."""
    from dfls_ros.drivers.sample_clock import SampleGrid

    rng = random.Random(11)
    g = SampleGrid()
    for stamp, arrival in _device_stream(rng, 17 * MS, 200, late=0.0):
        g.observe(stamp, arrival)
        g.fit()
    unknown = 0
    for i, (stamp, arrival) in enumerate(_device_stream(rng, 17 * MS, 200, start=200,
                                                        late=0.0)):
        extra = int(5.5 * MS) if i in (3, 40, 41) else 0  # one, then two in a row
        g.observe(stamp + extra, arrival + extra)
        unknown += g.fit() is None
        if i in (3, 40, 41):  # the next grid instant's deadline: 17 ms + p95 (~20 ms) on
            t = (stamp // (50 * MS) + 1) * 50 * MS
            assert 17 + 15 <= (g.deadline_ns(t) - t) / MS <= 17 + 21 + 1
    assert g.restarts == 0 and g.off_grid == 3 and unknown == 0
    # before the first fit: the outlier is in the window; the newest min_samples fit
    g = SampleGrid()
    known_at = None
    for i, (stamp, arrival) in enumerate(_device_stream(rng, 17 * MS, 120, late=0.0)):
        extra = int(5.5 * MS) if i == 2 else 0
        g.observe(stamp + extra, arrival + extra)
        if g.fit() is not None and known_at is None:
            known_at = i
    assert known_at is not None and known_at <= 2 + g.min_samples + 1, known_at


@pytest.mark.parametrize("loss", [0.5, 0.6])
def test_sample_grid_is_known_when_most_samples_are_lost(loss):
    """50-60 % loss: most gaps between stamps are two periods or more; the period comes from
    a low quantile of the gaps, each gap counts its own periods: the grid is known in nearly
    every sample after the first fit, its period 50 ms, and samples are counted lost."""
    from dfls_ros.drivers.sample_clock import SampleGrid

    rng = random.Random(12)
    g = SampleGrid()
    known = n = 0
    for stamp, arrival in _device_stream(rng, 17 * MS, 3000, loss=loss, late=0.0):
        g.observe(stamp, arrival)
        f = g.fit()
        n += 1
        if n > 2 * g.min_samples:
            known += f is not None
            if f is not None:
                assert abs(f[0] - 50 * MS) < 0.05 * MS and g.lost > 0
    assert known > 0.97 * (n - 2 * g.min_samples), (known, n)
    t = (stamp // (50 * MS) + 1) * 50 * MS  # the next sample 17 ms after, p95 ~20 ms
    assert 17 + 15 <= (g.deadline_ns(t) - t) / MS <= 17 + 21 + 1
