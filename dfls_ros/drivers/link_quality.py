"""Link quality: the share of the device's frames lost over a sliding window, with hysteresis.

A bench whose link loses most of its frames still delivers some set-points, so the device's
command watchdog (no set-point for 0.5 s) may never fire, while the controller flies on gappy,
late telemetry. The driver therefore judges the link itself: frames carry the sender's
sequence number, so over the last ``window_s`` seconds the loss is
``1 - received / (newest seq - oldest seq + 1)``. Above ``max_loss`` the link is *degraded*
(the driver stops forwarding set-points, disarms the bench and refuses to arm); it is
*restored* once the loss is at most three quarters of that over a window, a whole window later
(arming is then allowed again, never automatic). Sparse frames are judged too (90 % loss leaves
4 frames in 2 s, their sequence span tells the loss), and an outage within the window (a
blackout) counts as the loss it is. Only a window with fewer than two frames is not judged:
that is the telemetry timeout's to report.

Plain Python, no ROS: the driver feeds it received frames and polls it from its watchdog timer.
"""

from __future__ import annotations

from collections import deque

#: smallest sequence span (frames sent) over which the loss is judged (20 Hz: 0.5 s)
MIN_SPAN = 10
#: restored at this share of the limit (hysteresis: 30 % for the default 40 %)
RESTORE = 0.75


class FrameLossWindow:
    """Frame loss of one sender over a sliding wall-clock window (``update`` says when the link
    becomes degraded or restored).

    Parameters
    ----------
    window_s
        Length of the window [s].
    max_loss
        Loss fraction above which the link is degraded (restored at ``RESTORE * max_loss``).
    """

    def __init__(self, window_s: float, max_loss: float) -> None:
        if not (window_s > 0.0 and 0.0 < max_loss < 1.0):
            raise ValueError(f"need window_s > 0 and 0 < max_loss < 1, got {window_s}, "
                             f"{max_loss}")
        self.window_s, self.max_loss = float(window_s), float(max_loss)
        self._frames: deque[tuple[float, int]] = deque()
        self._start: float | None = None  # first frame since the last reset
        self._degraded_at = 0.0
        self.degraded = False
        self.degradations = 0

    def add(self, now: float, seq: int) -> None:
        """A valid frame with sequence number ``seq`` arrived at ``now`` [s, monotonic]."""
        if self._start is None:
            self._start = now
        self._frames.append((now, int(seq)))

    def reset(self) -> None:
        """Forget the frames (a new session); the degraded state is kept."""
        self._frames.clear()
        self._start = None

    def loss(self, now: float) -> float | None:
        """Loss fraction over the window ending at ``now`` (None: not a whole window since the
        last reset, fewer than two frames in it, or a sequence span under ``MIN_SPAN``)."""
        while self._frames and self._frames[0][0] < now - self.window_s:
            self._frames.popleft()
        if self._start is None or now - self._start < self.window_s or len(self._frames) < 2:
            return None
        seqs = [s for _, s in self._frames]
        span = max(seqs) - min(seqs) + 1
        if span < MIN_SPAN:
            return None
        return max(0.0, 1.0 - len(set(seqs)) / span)

    def update(self, now: float) -> str | None:
        """``"degraded"`` or ``"restored"`` when the state changes at ``now``, else None.
        Restored needs at most ``RESTORE`` times the limit over a window, a whole window after
        the degradation."""
        loss = self.loss(now)
        if loss is None:
            return None
        if not self.degraded and loss > self.max_loss:
            self.degraded = True
            self.degradations += 1
            self._degraded_at = now
            return "degraded"
        if (self.degraded and loss <= RESTORE * self.max_loss
                and now - self._degraded_at >= self.window_s):
            self.degraded = False
            return "restored"
        return None
