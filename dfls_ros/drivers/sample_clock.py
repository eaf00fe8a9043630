"""When a device sample was taken, on the host's clock: the stamp the driver republishes it with.

Every frame carries ``t_ns``, the sender's monotonic clock when it sent the frame (the device
sends TELEMETRY in the same tick it samples the plant). Stamping a sample with its *arrival*
time instead puts the link's delay and jitter into the stamp: behind a 0-20 ms jitter a ramp of
10 kgf/s then reads up to 0.2 kgf low at its stamp, and a controller that waits for "a sample
stamped at or after the instant" may step on one taken up to a sample period before it.

The device clock and the host clock differ by an unknown offset (two hosts), and each frame
arrives after an unknown delay. Their sum, ``arrival - t_ns``, is observed for every frame; its
minimum over a sliding window is the offset plus the link's smallest delay (the usual
minimum-delay filter of clock synchronisation: jitter only ever adds delay). A sample is then
stamped ``t_ns + that minimum``, i.e. ``arrival - excess``, where ``excess`` is this frame's
delay above the smallest one: the sample's own instant, late only by the link's floor (tens of
microseconds on loopback, never in the future), whatever the jitter.

The window follows a slow drift of the two clocks; a new session (device restart: maybe a new
clock) starts it anew (the driver calls :meth:`SampleClock.reset`). Within a session the
sender's clock is monotonic (the protocol's ``t_ns``), so a large excess is a real delay (a
stalled host, a held-back frame), never a clock jump: the sample keeps its old instant and is
stale for the controller as it should be (restarting the window there would stamp it at its
arrival and the frames after it earlier: out of order). Plain Python, no ROS.
"""

from __future__ import annotations

from collections import deque

__all__ = ["SampleClock"]


class SampleClock:
    """Sliding minimum of ``arrival - sent`` over the last ``window_s`` of arrivals.

    Parameters
    ----------
    window_s
        Length of the window [s] (arrival time).
    """

    def __init__(self, window_s: float = 10.0) -> None:
        if not window_s > 0:
            raise ValueError("window_s must be > 0")
        self.window_ns = int(window_s * 1e9)
        self._mins: deque[tuple[int, int]] = deque()  # (arrival, offset), offsets increasing
        self.last_excess_ns = 0
        self.max_excess_seen_ns = 0

    def reset(self) -> None:
        self._mins.clear()

    @property
    def offset_ns(self) -> int | None:
        """The window's ``min(arrival - sent)`` [ns], None before the first frame."""
        return self._mins[0][1] if self._mins else None

    def excess_ns(self, sent_ns: int, arrival_ns: int) -> int:
        """Feed one frame (sender clock ``sent_ns``, receiver clock ``arrival_ns``); return its
        delay above the window's smallest [ns] (>= 0): its sample instant is ``arrival_ns``
        minus this, on the receiver's clock."""
        off = arrival_ns - sent_ns
        q = self._mins
        while q and q[-1][1] >= off:  # monotonic deque: the minimum is at the front
            q.pop()
        q.append((arrival_ns, off))
        while q[0][0] < arrival_ns - self.window_ns:
            q.popleft()
        excess = off - q[0][1]
        self.last_excess_ns = excess
        self.max_excess_seen_ns = max(self.max_excess_seen_ns, excess)
        return excess
