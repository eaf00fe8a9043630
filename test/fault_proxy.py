"""Seeded user-space fault proxy for the bench link (a test utility; this kernel has no netem).

It sits between ``bench_driver`` and ``bench_device`` on loopback::

    driver --> [a] proxy [b] --> device        (host -> device direction: "h2d")
    driver <-- [a] proxy [b] <-- device        (device -> host direction: "d2h")

``a`` is the port the driver sends to (its ``device_port``), ``b`` the port the device sends to
(its ``--peer``); the proxy forwards to the real ports. Per direction and seeded
(``random.Random(seed)`` per direction, one draw sequence per datagram, so a given seed gives
the same fault pattern for the same traffic), it can:

* drop (``loss``), delay (``delay`` + uniform ``jitter``), duplicate (``dup``), reorder (hold a
  datagram back by ``reorder_by`` s with probability ``reorder``), corrupt (flip 1-3 bits with
  probability ``corrupt``);
* inject forged datagrams (frames of the protocol tagged with a key the link does not hold) and
  replays of captured datagrams (sent again ``replay_after`` s or more later), each at
  ``forge_hz`` / ``replay_hz``, once both directions have carried traffic (both ends listen);
* black the link out (:meth:`FaultProxy.blackout`, :meth:`FaultProxy.cut`).

Both directions' datagrams are also decoded without a key (an observer, as anyone on the
segment can: the link is authenticated, not encrypted), so a test sees what the device sends
while the driver cannot. Every fault is counted in :attr:`FaultProxy.stats`.

Use in-process (``FaultProxy(...)``, a thread) or as a process::

    python test/fault_proxy.py --listen-a A --listen-b B --device D --driver H --seed 1 \\
        --loss 0.1 --jitter 0.02 --dup 0.02 --reorder 0.02 [--duration S] [--stats FILE]
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import os
import random
import secrets
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dfls_ros.drivers import protocol as p  # noqa: E402
from dfls_ros.drivers.protocol import FrameType  # noqa: E402


@dataclass
class Faults:
    """Fault rates of one direction (probabilities per datagram; times in s; rates in Hz)."""

    loss: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0  # extra delay, uniform in [0, jitter]
    dup: float = 0.0
    reorder: float = 0.0
    reorder_by: float = 0.06
    corrupt: float = 0.0
    forge_hz: float = 0.0
    replay_hz: float = 0.0
    replay_after: float = 0.5


@dataclass
class DirStats:
    datagrams: int = 0
    forwarded: int = 0
    dropped: int = 0
    blacked_out: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    forged: int = 0
    replayed: int = 0
    frames: dict[str, int] = field(default_factory=dict)  # decoded (observer), by type


class FaultProxy:
    """The proxy (a daemon thread); ``close()`` stops it. See the module docstring."""

    def __init__(self, device: tuple[str, int], driver: tuple[str, int],
                 h2d: Faults | None = None, d2h: Faults | None = None, seed: int = 0,
                 listen_a: int = 0, listen_b: int = 0, realtime: bool = True) -> None:
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", listen_a))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", listen_b))
        for s in (self.a, self.b):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.setblocking(False)
        self.port_a = self.a.getsockname()[1]
        self.port_b = self.b.getsockname()[1]
        self.device = device
        self.driver = driver
        self.faults = {"h2d": h2d or Faults(), "d2h": d2h or Faults()}
        # datagram fates and injections on separate generators: the i-th datagram's fate
        # depends on the seed and i only, however many injections the timing interleaves
        self._rng = {"h2d": random.Random(f"{seed}:h2d"), "d2h": random.Random(f"{seed}:d2h")}
        self._inject_rng = {d: random.Random(f"{seed}:{d}:inject") for d in ("h2d", "d2h")}
        self.stats = {"h2d": DirStats(), "d2h": DirStats()}
        self.observed: dict[str, list[tuple[float, p.Frame]]] = {"h2d": [], "d2h": []}
        #: (monotonic time, "forged" | "replayed") of every injected datagram, per direction
        self.injected: dict[str, list[tuple[float, str]]] = {"h2d": [], "d2h": []}
        self._obs = {"h2d": p.StreamDecoder(), "d2h": p.StreamDecoder()}
        self._captured: dict[str, list[tuple[float, bytes]]] = {"h2d": [], "d2h": []}
        self._forge_key = secrets.token_bytes(32)
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._tie = itertools.count()
        self._cut_until = 0.0
        self._cut = False
        self._next_inject = {(d, k): 0.0 for d in ("h2d", "d2h") for k in ("forge", "replay")}
        self.send_errors: list[str] = []
        self.lock = threading.Lock()
        self.realtime = realtime
        self.scheduling = "default"
        self._last_sid = {"h2d": 0, "d2h": 0}
        self._stop_r, self._stop_w = socket.socketpair()
        self._thread = threading.Thread(target=self._run, name="fault_proxy", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ control
    def set_faults(self, direction: str, faults: Faults) -> None:
        with self.lock:
            self.faults[direction] = faults

    def cut(self, on: bool = True) -> None:
        """Black the link out (both directions) until ``cut(False)``."""
        with self.lock:
            self._cut = on

    def blackout(self, seconds: float) -> float:
        """Black the link out for ``seconds`` from now; returns the start (monotonic)."""
        now = time.monotonic()
        with self.lock:
            self._cut_until = now + seconds
        return now

    def blacked_out(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        return self._cut or now < self._cut_until

    def close(self) -> None:
        try:
            self._stop_w.send(b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for s in (self.a, self.b, self._stop_r, self._stop_w):
            s.close()

    def summary(self) -> dict:
        with self.lock:
            return {d: dict(vars(s)) for d, s in self.stats.items()}

    # ------------------------------------------------------------------ internals
    def _out(self, direction: str) -> tuple[socket.socket, tuple[str, int]]:
        return (self.b, self.device) if direction == "h2d" else (self.a, self.driver)

    def _emit(self, direction: str, data: bytes) -> None:
        sock, dest = self._out(direction)
        try:
            sock.sendto(data, dest)
        except OSError as exc:
            self.send_errors.append(repr(exc))

    def _schedule(self, at: float, direction: str, data: bytes) -> None:
        heapq.heappush(self._queue, (at, next(self._tie), direction, data))

    def _observe(self, direction: str, data: bytes, now: float) -> None:
        st = self.stats[direction]
        for f in self._obs[direction].feed_datagram(data):
            st.frames[f.type.name] = st.frames.get(f.type.name, 0) + 1
            if f.session:
                self._last_sid[direction] = f.session
            self.observed[direction].append((now, f))

    def _ingress(self, direction: str, data: bytes, now: float) -> None:
        f = self.faults[direction]
        rng = self._rng[direction]
        st = self.stats[direction]
        st.datagrams += 1
        self._observe(direction, data, now)
        cap = self._captured[direction]
        cap.append((now, data))
        if len(cap) > 400:
            del cap[:200]
        # one fixed sequence of draws per datagram: the pattern depends on the seed only
        r_loss, r_dup, r_reo, r_cor, r_jit = (rng.random() for _ in range(5))
        flips = [rng.random() for _ in range(4)]  # drawn always: the sequence stays aligned
        if self.blacked_out(now):
            st.blacked_out += 1
            return
        if r_loss < f.loss:
            st.dropped += 1
            return
        if r_cor < f.corrupt:
            bad = bytearray(data)
            for r in flips[1:2 + int(flips[0] * 3)]:  # 1-3 bits
                bit = int(r * 8 * len(bad))
                bad[bit // 8] ^= 1 << (bit % 8)
            data = bytes(bad)
            st.corrupted += 1
        delay = f.delay + f.jitter * r_jit
        if r_reo < f.reorder:
            delay += f.reorder_by
            st.reordered += 1
        copies = 2 if r_dup < f.dup else 1
        st.duplicated += copies - 1
        for k in range(copies):
            st.forwarded += 1
            if delay <= 0 and k == 0:
                self._emit(direction, data)
            else:
                self._schedule(now + delay + 0.001 * k, direction, data)

    def _inject(self, now: float) -> None:
        if not (self.stats["h2d"].datagrams and self.stats["d2h"].datagrams):
            return  # the link is not up yet (an end may not even be listening)
        for direction in ("h2d", "d2h"):
            f = self.faults[direction]
            st = self.stats[direction]
            rng = self._inject_rng[direction]
            if f.forge_hz > 0 and now >= self._next_inject[(direction, "forge")]:
                self._next_inject[(direction, "forge")] = now + 1.0 / f.forge_hz
                self._emit(direction, self._forged(direction, rng))
                st.forged += 1
                self.injected[direction].append((now, "forged"))
            if f.replay_hz > 0 and now >= self._next_inject[(direction, "replay")]:
                old = [d for t, d in self._captured[direction] if now - t >= f.replay_after]
                if old:
                    self._next_inject[(direction, "replay")] = now + 1.0 / f.replay_hz
                    self._emit(direction, old[rng.randrange(len(old))])
                    st.replayed += 1
                    self.injected[direction].append((now, "replayed"))

    def _forged(self, direction: str, rng: random.Random) -> bytes:
        """A well-formed frame (valid CRC) of the current session id, tagged with a key the
        link does not hold: what an attacker on the segment can make."""
        obs = self.observed[direction]
        sid = self._last_sid[direction]  # the running session (0 before the first one)
        seq = (obs[-1][1].seq + 1) if obs else 0
        if direction == "h2d":
            kind = rng.choice([(FrameType.SETPOINT, p.Setpoint(0.9, 0.0055)),
                               (FrameType.ARM, p.EMPTY), (FrameType.CLEAR, p.EMPTY)])
        else:
            kind = (FrameType.TELEMETRY, p.Telemetry(0.0, 0.0, 1.0, 0.0, 1e5, 0.05, 0.0011, 0))
        return p.encode_frame(kind[0], seq, time.monotonic_ns(), kind[1], session=sid,
                              key=self._forge_key)

    def _run(self) -> None:
        if self.realtime:  # like dfls-bench's nodes: a network does not stall with the host
            try:
                os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(20))  # this thread
                self.scheduling = "SCHED_RR"
            except (PermissionError, OSError, AttributeError):
                pass
        while True:
            with self.lock:
                wait = 0.01
                if self._queue:
                    wait = max(0.0, min(wait, self._queue[0][0] - time.monotonic()))
            try:
                ready, _, _ = select.select([self.a, self.b, self._stop_r], [], [], wait)
            except (OSError, ValueError):
                return
            if self._stop_r in ready:
                return
            now = time.monotonic()
            with self.lock:
                for s in ready:
                    while True:
                        try:
                            data, _ = s.recvfrom(65535)
                        except (BlockingIOError, InterruptedError, OSError):
                            break
                        self._ingress("h2d" if s is self.a else "d2h", data, now)
                while self._queue and self._queue[0][0] <= now:
                    _, _, direction, data = heapq.heappop(self._queue)
                    if self.blacked_out(now):
                        self.stats[direction].blacked_out += 1
                        continue
                    self._emit(direction, data)
                self._inject(now)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--listen-a", type=int, default=0, help="port the driver sends to")
    ap.add_argument("--listen-b", type=int, default=0, help="port the device sends to")
    ap.add_argument("--device", type=int, required=True, help="the device's UDP port")
    ap.add_argument("--driver", type=int, required=True, help="the driver's UDP port")
    ap.add_argument("--seed", type=int, default=0)
    for name in ("loss", "delay", "jitter", "dup", "reorder", "corrupt", "forge_hz",
                 "replay_hz"):
        ap.add_argument(f"--{name.replace('_', '-')}", type=float, default=0.0)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--stats", default=None, help="write the fault counts (JSON) here at exit")
    args = ap.parse_args(argv)
    faults = Faults(loss=args.loss, delay=args.delay, jitter=args.jitter, dup=args.dup,
                    reorder=args.reorder, corrupt=args.corrupt, forge_hz=args.forge_hz,
                    replay_hz=args.replay_hz)
    proxy = FaultProxy(("127.0.0.1", args.device), ("127.0.0.1", args.driver), faults,
                       Faults(**vars(faults)), args.seed, args.listen_a, args.listen_b)
    print(f"fault_proxy ready a={proxy.port_a} b={proxy.port_b}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait(args.duration)
    proxy.close()
    text = json.dumps(proxy.summary())
    if args.stats:
        Path(args.stats).write_text(text)
    print(text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
