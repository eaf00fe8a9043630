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
