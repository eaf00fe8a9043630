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

import math
from collections import deque
from typing import Any

import numpy as np

__all__ = ["SampleClock", "SampleDeadlines", "SampleGrid"]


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


class SampleGrid:
    """One sampled stream's grid as its receiver sees it, from ``(stamp, arrival)`` pairs.

    A bench samples on its own clock: every ``period`` at a phase of its own, and each sample
    arrives after a delay that varies (link jitter, the driver, DDS). With stamps that carry
    the sample's instant (``stamp_source: device``) both are measurable: a least-squares line
    through the last ``window`` stamps gives period and phase, ``arrival - stamp`` the delay.
    The period's first guess is a low quantile (``gap_quantile``) of the gaps between stamps,
    not their median: with more than half of the samples lost most gaps are several periods;
    each gap then counts its whole periods on its own. :meth:`deadline_ns` is when the first
    sample stamped at or after an instant is *overdue*: its expected stamp plus the p95
    (``delay_quantile``) of the window's delays and the stamps' largest residual plus a guard,
    on a stream that loses samples (one at least missing from the window's grid).

    None while the grid is unknown: fewer than ``min_samples`` regular stamps (at the start
    and after a restart), or stamps off a regular grid by more than ``max_residual_s`` (arrival
    stamps carry the jitter). On a known grid a stamp off it (a device tick delayed under load)
    is set aside, not fitted: the grid stays known; ``confirm`` off-grid stamps in a row
    restart the window with them (a restarted device's new phase, or stamps that stopped being
    regular). A fit that fails on more than ``min_samples`` stamps is retried on the newest
    ``min_samples`` and the window trimmed to them when those fit (stamps before a new phase
    or an outlier taken in before the first fit then cost ``min_samples``, not the whole
    window). Plain Python, no ROS.
    """

    def __init__(self, window: int = 64, min_samples: int = 16,
                 max_residual_s: float = 0.003, refit: int = 8,
                 delay_quantile: float = 0.95, confirm: int = 3,
                 gap_quantile: float = 0.1) -> None:
        if not 3 <= min_samples <= window or not max_residual_s > 0 or refit < 1 \
                or confirm < 2 or not 0.0 <= gap_quantile <= 0.5:
            raise ValueError("need window >= min_samples >= 3, max_residual_s > 0, refit >= 1, "
                             "confirm >= 2, 0 <= gap_quantile <= 0.5")
        self._stamps: deque[int] = deque(maxlen=window)
        self._delays: deque[int] = deque(maxlen=window)
        self._off: list[tuple[int, int]] = []  # off-grid (stamp, delay) in a row, set aside
        self.min_samples, self.refit, self.confirm = min_samples, refit, confirm
        self.delay_quantile, self.gap_quantile = delay_quantile, gap_quantile
        self._delay_q = 0
        self.max_residual_ns = int(max_residual_s * 1e9)
        self._fit: tuple[float, int, float] | None = None  # period, a grid instant, residual
        self.lost = 0  # samples missing from the window's grid (as of the fit)
        self._new = 0  # stamps since the fit
        self._fitted = False  # fit() has run: with no new stamp its result stands, even None
        self.restarts = 0
        self.off_grid = 0  # stamps set aside (off a known grid), counted

    def observe(self, stamp_ns: int, arrival_ns: int) -> None:
        """One sample: its stamp and its arrival on the receiver's clock [ns]. A stamp not
        newer than the last one (the same sample again) is ignored; one off a known grid by
        more than the residual allows is set aside, and ``confirm`` of them in a row restart
        the window (a new phase, or irregular stamps)."""
        s = self._stamps
        last = self._off[-1][0] if self._off else (s[-1] if s else None)
        if last is not None and stamp_ns <= last:
            return
        fit = self._fit
        if fit is not None:
            off = (stamp_ns - fit[1]) % fit[0]
            if min(off, fit[0] - off) > self.max_residual_ns + fit[2]:
                self.off_grid += 1
                self._off.append((stamp_ns, arrival_ns - stamp_ns))
                if len(self._off) < self.confirm:
                    return
                s.clear()
                self._delays.clear()
                self._fit = None
                self.restarts += 1
                for st, dl in self._off:
                    s.append(st)
                    self._delays.append(dl)
                self._new += len(self._off)
                self._off.clear()
                return
        self._off.clear()  # back on the grid: what was set aside was an outlier
        s.append(stamp_ns)
        self._delays.append(arrival_ns - stamp_ns)
        self._new += 1

    def _grid(self, stamps: list[int]) -> tuple[float, float, float, int] | None:
        """Least-squares grid of ``stamps`` relative to the last one: (period, phase, largest
        |residual|, samples missing) [ns], None if they are no regular grid."""
        rel = np.array([x - stamps[-1] for x in stamps], np.float64)
        gaps = np.diff(rel)
        p0 = float(np.sort(gaps)[int(self.gap_quantile * (len(gaps) - 1))])  # one period
        if not p0 > 0:
            return None
        n = np.round(gaps / p0)  # each gap: its whole periods (lost samples in between)
        if not bool(np.all(n >= 1)):  # two stamps in one period: not a grid
            return None
        k = np.concatenate(([0.0], np.cumsum(n)))
        kc, rc = k - k.mean(), rel - rel.mean()
        period = float(kc @ rc) / float(kc @ kc)  # least squares: rel = phase + period * k
        phase = float(rel.mean()) - period * float(k.mean())
        res = float(np.max(np.abs(rel - (phase + period * k))))
        if not period > 0 or res > self.max_residual_ns:
            return None
        return period, phase, res, int(k[-1]) + 1 - len(k)

    def fit(self) -> tuple[float, int, float] | None:
        """(period [ns], one grid instant [ns], largest |residual| of the window's stamps
        [ns]), refitted every ``refit`` new stamps; None while unknown."""
        if (self._fit is not None and self._new < self.refit) or (self._fitted
                                                                  and self._new == 0):
            return self._fit  # (an unknown grid is not refitted before a new stamp: the
            # controller asks every period, ~0.1 ms per stream on a window of 64)
        self._fit, self._new, self._fitted = None, 0, True
        dl = sorted(self._delays)
        self._delay_q = dl[int(self.delay_quantile * (len(dl) - 1))] if dl else 0
        if len(self._stamps) < self.min_samples:
            return None
        stamps = list(self._stamps)
        g = self._grid(stamps)
        if g is None and len(stamps) > self.min_samples:
            g = self._grid(stamps[-self.min_samples:])
            if g is not None:  # the newest fit: drop what came before them
                for _ in range(len(stamps) - self.min_samples):
                    self._stamps.popleft()
                    self._delays.popleft()
                dl = sorted(self._delays)
                self._delay_q = dl[int(self.delay_quantile * (len(dl) - 1))]
        if g is None:
            return None
        period, phase, res, self.lost = g
        self._fit = (period, stamps[-1] + int(round(phase)), res)
        return self._fit

    def deadline_ns(self, t_ns: int, guard_ns: int = 0) -> int | None:
        """When the first sample stamped at or after ``t_ns`` (within the stamps' residual) is
        overdue on the receiver's clock; None if the grid is unknown or no sample of the
        window is missing (a stream that does not lose samples: a late one is only late, and
        waiting for it costs nothing but its delay)."""
        fit = self.fit()
        if fit is None or self.lost == 0:
            return None
        period, base, res = fit
        expected = base + period * math.ceil((t_ns - res - base) / period)
        return int(expected + self._delay_q + res) + guard_ns


class SampleDeadlines:
    """The deadline of a set of streams (a period needs a sample of each): the latest of
    their :class:`SampleGrid` deadlines, None while any grid is unknown."""

    def __init__(self, topics: tuple[str, ...] | list[str], **grid: Any) -> None:
        self.grids = {t: SampleGrid(**grid) for t in topics}

    def observe(self, topic: str, stamp_ns: int, arrival_ns: int) -> None:
        g = self.grids.get(topic)
        if g is not None:
            g.observe(stamp_ns, arrival_ns)

    def known(self) -> bool:
        """Every stream's grid is known (its stamps are measurably sample instants)."""
        return all(g.fit() is not None for g in self.grids.values())

    def deadline_ns(self, t_ns: int, guard_ns: int = 0) -> int | None:
        out = None
        for g in self.grids.values():
            d = g.deadline_ns(t_ns, guard_ns)
            if d is None:
                return None
            out = d if out is None else max(out, d)
        return out
