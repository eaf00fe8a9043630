"""Emulated bench electronics: the plant behind the safety supervisor, on the UDP wire protocol.

A plain process (not a ROS node), standing in for the box a real bench would have between its
engine and the network: it samples the plant (:class:`dfls_ros.plant.DFLSPlant`, stepped at
``1/rate``), sends a TELEMETRY frame per step to ``--peer``, a DIAG frame once a second, takes
SETPOINT and ARM/DISARM/ESTOP/CLEAR frames on ``--port`` (answering each request with an ACK to
its sender) and applies to the actuators only what :class:`SafetySupervisor` lets through.
Protocol: :mod:`dfls_ros.drivers.protocol`, docs/bench_protocol.md.

The link is authenticated (:mod:`dfls_ros.drivers.link`): frames are sent and acted on only in
a session opened by a host holding a key of ``--key-file`` (a 0600 file, re-read when it
changes: key rotation without a restart). Without a key file the device serves telemetry but
refuses set-points, ARM and CLEAR, unless ``--insecure-loopback`` (loopback addresses only).

Usage::

    bench_device --port 47810 --peer 127.0.0.1:47811 --rate 20 --key-file FILE
                 [--plant-params FILE] [--supervisor-config FILE] [--seed N]
                 [--noise-lambda STD ...] [--duration S] [--insecure-loopback]

Prints one line ``bench_device ready port=<udp port> ...`` on stdout once it is serving, and
exits 0 on SIGINT/SIGTERM (actuators to the safe set-point first), 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import inspect
import logging
import math
import random
import select
import signal
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from dfls_ros.cli_args import seed as seed_arg
from dfls_ros.drivers import protocol as proto
from dfls_ros.drivers.link import HOST_TO_DEVICE, MOVING_TYPES, DeviceEndpoint
from dfls_ros.drivers.link_auth import KeyFileError, KeyRing
from dfls_ros.drivers.protocol import FrameType, Status, TripReason
from dfls_ros.drivers.supervisor import SafetySupervisor, SupervisorConfig
from dfls_ros.process import freeze_startup_heap

LOG = logging.getLogger("bench_device")
Address = tuple[str, int]

#: measured channels that can get additive Gaussian sensor noise (std in SI units)
NOISE_CHANNELS = ("engine_speed", "engine_torque", "lambda_", "thrust", "manifold_pressure")
__all__ = ["HOST_TO_DEVICE", "BenchDevice", "main"]
MAX_CATCH_UP_STEPS = 5  # after a stall, at most this many plant steps are run at once


class BenchDevice:
    """Device logic without sockets or clocks (``now`` is passed in, ``send`` is injected).

    Parameters
    ----------
    plant
        An object with ``reset(u)`` and ``step(u, dt)`` returning a ``PlantOutput``
        (u = (TPS %, fuel kg/s)), e.g. :class:`dfls_ros.plant.DFLSPlant`.
    supervisor
        The safety supervisor whose output drives the plant.
    send
        ``send(data, address)``: transmits one datagram.
    peer
        Telemetry / DIAG destination.
    rate
        Plant step and telemetry rate, Hz.
    link
        The authenticated link endpoint (:class:`DeviceEndpoint`); default: no key, monitor
        only (telemetry to a session opened with the public key; nothing moves the engine).
    """

    def __init__(self, plant: Any, supervisor: SafetySupervisor,
                 send: Callable[[bytes, Address], None], peer: Address, rate: float,
                 now: float, clock_ns: Callable[[], int] = time.monotonic_ns,
                 noise: dict[str, float] | None = None, seed: int = 0,
                 diag_period: float = 1.0, accept_from: str | None = None,
                 link: DeviceEndpoint | None = None) -> None:
        self.plant = plant
        self.sup = supervisor
        self._send = send
        self.peer = peer
        self.period = 1.0 / rate
        self.link = link if link is not None else DeviceEndpoint(None, clock_ns=clock_ns)
        self.decoder = self.link.decoder
        self.counters = {"overruns": 0, "tx_errors": 0, "plant_errors": 0, "steps": 0,
                         "foreign_datagrams": 0, "unauthenticated_commands": 0,
                         "late_dropped": 0}
        self._rejected_seen = 0
        self.accept_from = accept_from
        self._rng = random.Random(seed)
        self._noise = {k: float(v) for k, v in (noise or {}).items() if v}
        unknown = set(self._noise) - set(NOISE_CHANNELS)
        if unknown:
            raise ValueError(f"unknown noise channel(s): {sorted(unknown)}")
        self._diag_period = float(diag_period)
        self._next_diag = now
        self._overrun_flag = False
        thr, fuel = supervisor.output
        self.last = plant.reset(u=(100.0 * thr, fuel))
        supervisor.observe(self.last.engine_speed, self.last.lambda_, now)

    # ----------------------------------------------------------------- link
    def _tx(self, ftype: FrameType, payload: proto.Payload, addr: Address) -> None:
        out = self.link.encode(ftype, payload)
        if out is not None:
            self._tx_raw(out[1], addr)

    def _tx_raw(self, data: bytes, addr: Address) -> None:
        try:
            self._send(data, addr)
        except OSError:
            self.counters["tx_errors"] += 1

    def _refuse(self, frame: proto.Frame, counter: str, reason: TripReason,
                addr: Address) -> None:
        self.counters[counter] += 1
        if frame.type in proto.REQUEST_TYPES and counter == "unauthenticated_commands":
            self._tx(FrameType.ACK, proto.Ack(frame.seq, int(frame.type), False, int(reason),
                                              int(self.sup.state)), addr)

    def handle_datagram(self, data: bytes, addr: Address, now: float) -> None:
        """Decode one received datagram (one validation path: CRC, session, tag, replay
        window) and act on every valid frame in it. Set-points, ARM and CLEAR need an
        authenticated session and are dropped when late (reordered); ESTOP and DISARM move to
        the safe side and are acted on whenever they verify."""
        if self.accept_from is not None and addr[0] != self.accept_from:
            self.counters["foreign_datagrams"] += 1
            return
        for frame in self.link.decoder.feed_datagram(data):
            if frame.type == FrameType.HELLO:
                challenge = self.link.answer_hello(frame.payload)
                if challenge is not None:
                    self._tx_raw(challenge, addr)
                continue
            if frame.type == FrameType.CONFIRM:
                LOG.info("session %08x open (key %d%s)", frame.session,
                         self.link.session.keys.key_id if self.link.session else -1,
                         "" if self.link.trusted else ", not authenticated: monitor only")
                continue
            if frame.type in MOVING_TYPES:
                if not self.link.trusted:
                    self._refuse(frame, "unauthenticated_commands",
                                 TripReason.NOT_AUTHENTICATED, addr)
                    continue
                if frame.late:  # an older command after a newer one: never applied
                    self._refuse(frame, "late_dropped", TripReason.NONE, addr)
                    continue
            if frame.type == FrameType.SETPOINT:
                sp = frame.payload
                self.sup.command(sp.throttle, sp.fuel_flow, now)
                continue
            handler = {
                FrameType.ARM: self.sup.request_arm,
                FrameType.DISARM: self.sup.request_disarm,
                FrameType.ESTOP: self.sup.request_estop,
                FrameType.CLEAR: self.sup.request_clear,
            }[frame.type]
            accepted, reason = handler(now)
            if frame.type == FrameType.ARM:
                LOG.info("ARM %s%s", "accepted" if accepted else "refused: ",
                         "" if accepted else reason.name)
            else:
                LOG.info("%s -> state %s", frame.type.name, self.sup.state.name)
            ack = proto.Ack(frame.seq, int(frame.type), accepted, int(reason),
                            int(self.sup.state))
            self._tx(FrameType.ACK, ack, addr)

    # ----------------------------------------------------------------- periodic
    def note_overrun(self, missed: int) -> None:
        self.counters["overruns"] += missed
        self._overrun_flag = True

    def tick(self, now: float, steps: int = 1) -> proto.Telemetry:
        """One period: supervisor -> actuators -> plant ``steps`` x ``1/rate`` -> telemetry."""
        out = self.last
        for _ in range(steps):
            thr, fuel = self.sup.update(now)
            try:
                out = self.plant.step(u=(100.0 * thr, fuel), dt=self.period)
            except (ValueError, ArithmeticError):
                self.counters["plant_errors"] += 1
                self.sup.request_estop(now)
                break
            self.counters["steps"] += 1
        self.last = out
        self.sup.observe(out.engine_speed, out.lambda_, now)
        self.sup.update(now)  # a trip found by observe() takes effect in this frame's status
        status = self.sup.status_bits()
        if self.link.rejected != self._rejected_seen:
            self._rejected_seen = self.link.rejected
            status |= int(Status.LINK_REJECT)
        if self._overrun_flag:
            status |= int(Status.OVERRUN)
            self._overrun_flag = False
        meas = {"engine_speed": out.engine_speed, "engine_torque": out.engine_torque,
                "lambda_": out.lambda_, "thrust": out.thrust,
                "manifold_pressure": out.manifold_pressure}
        for ch in NOISE_CHANNELS:  # fixed order: reproducible for a given seed
            if ch in self._noise:
                meas[ch] += self._rng.gauss(0.0, self._noise[ch])
        tel = proto.Telemetry(meas["engine_speed"], meas["engine_torque"], meas["lambda_"],
                              meas["thrust"], meas["manifold_pressure"], out.throttle / 100.0,
                              out.fuel_flow, status)
        self._tx(FrameType.TELEMETRY, tel, self.peer)
        if now >= self._next_diag:
            self._next_diag = now + self._diag_period
            self.poll_keys()
            self._tx(FrameType.DIAG, self.diag(), self.peer)
        return tel

    def poll_keys(self) -> None:
        """Re-read the key file if it changed (rotation without a restart)."""
        had = self.link.session
        if self.link.reload_keys():
            LOG.info("key file reloaded: key ids %s", sorted(self.link.ring.keys))
            if had is not None and self.link.session is None:
                LOG.warning("session %08x closed: its key was withdrawn", had.sid)
        elif self.link.last_key_error and self.link.counters["key_reload_errors"]:
            LOG.debug("key file not reloaded: %s", self.link.last_key_error)

    def diag(self) -> proto.Diag:
        c: dict[str, int] = {}
        c.update(self.link.stats())
        c.update(self.sup.counters)
        c.update(self.counters)
        c["tx_frames"] = self.link.frames_sent + 1  # this DIAG frame included
        return proto.Diag(int(self.sup.state), int(self.sup.last_trip), c)

    def shutdown(self, now: float) -> None:
        """Actuators to the safe set-point (disarm; a latched state stays latched)."""
        self.sup.request_disarm(now)
        self.sup.update(now)


# --------------------------------------------------------------------------- process
def parse_address(text: str, default_host: str = "127.0.0.1") -> Address:
    """``HOST:PORT`` or ``PORT`` -> (host, port); ValueError if malformed."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    port_i = int(port)
    if not 0 < port_i < 65536:
        raise ValueError(f"port out of range: {port_i}")
    socket.inet_aton(host or default_host)
    return host or default_host, port_i


def _is_loopback(host: str) -> bool:
    return host.startswith("127.")


def _make_plant(plant_params: str | None, seed: int) -> Any:
    from dfls_ros.plant import DFLSPlant, load_plant_params

    params = load_plant_params(overrides=plant_params or None)  # the flag: overrides
    if "seed" in inspect.signature(DFLSPlant).parameters:
        return DFLSPlant(params, seed=seed)
    return DFLSPlant(params)


def load_supervisor_config(path: str | None) -> SupervisorConfig:
    """YAML mapping of :class:`SupervisorConfig` fields (optionally under ``supervisor:``)."""
    if not path:
        return SupervisorConfig().validate()
    data = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of supervisor parameters")
    if isinstance(data.get("supervisor"), dict):
        data = data["supervisor"]
    return SupervisorConfig.from_mapping(data)


def build_arg_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="bench_device",
        description="Emulated DFLS bench electronics: plant + safety supervisor on UDP "
                    "(docs/bench_protocol.md).")
    ap.add_argument("--port", type=int, default=proto.DEFAULT_DEVICE_PORT,
                    help="UDP port to receive set-points/requests on (0: any free port)")
    ap.add_argument("--bind", default="127.0.0.1", help="address to bind (default loopback)")
    ap.add_argument("--peer", default=f"127.0.0.1:{proto.DEFAULT_HOST_PORT}",
                    help="HOST:PORT that receives telemetry and DIAG frames")
    ap.add_argument("--accept-from", default=None,
                    help="only this source address may send set-points/requests "
                         "(default: the --peer host; 'any' to accept all)")
    ap.add_argument("--key-file", default=None,
                    help="file of pre-shared link keys ('<id> <hex>' lines, mode 0600; the "
                         "key itself never goes on a command line); re-read when it changes")
    ap.add_argument("--insecure-loopback", action="store_true",
                    help="without a key: accept set-points from unauthenticated sessions "
                         "(only with loopback --bind, --peer and --accept-from; not with "
                         "--key-file)")
    ap.add_argument("--rate", type=float, default=20.0,
                    help="plant step and telemetry rate, Hz (default 20, the contract's rate)")
    ap.add_argument("--plant-params", default=None,
                    help="YAML overrides of config/plant.yaml")
    ap.add_argument("--supervisor-config", default=None,
                    help="YAML mapping of supervisor limits (SupervisorConfig fields)")
    ap.add_argument("--seed", type=seed_arg, default=0, help="seed of plant and sensor noise")
    ap.add_argument("--noise-speed", type=float, default=0.0,
                    help="std of additive engine speed measurement noise, rad/s")
    ap.add_argument("--noise-torque", type=float, default=0.0,
                    help="std of additive engine torque measurement noise, N.m")
    ap.add_argument("--noise-lambda", type=float, default=0.0,
                    help="std of additive lambda measurement noise")
    ap.add_argument("--noise-thrust", type=float, default=0.0,
                    help="std of additive thrust measurement noise, N")
    ap.add_argument("--noise-pressure", type=float, default=0.0,
                    help="std of additive manifold pressure measurement noise, Pa")
    ap.add_argument("--duration", type=float, default=None,
                    help="exit after this many seconds (default: run until signalled)")
    ap.add_argument("--log-level", default="INFO")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_arg_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="[%(name)s] %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        if not (math.isfinite(args.rate) and 0.5 <= args.rate <= 1000.0):
            raise ValueError(f"--rate must be within 0.5..1000 Hz, got {args.rate}")
        if not 0 <= args.port < 65536:
            raise ValueError(f"--port out of range: {args.port}")
        noise = {"engine_speed": args.noise_speed, "engine_torque": args.noise_torque,
                 "lambda_": args.noise_lambda, "thrust": args.noise_thrust,
                 "manifold_pressure": args.noise_pressure}
        for name, v in noise.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"noise std of {name} must be >= 0, got {v}")
        peer = parse_address(args.peer)
        accept_from = peer[0] if args.accept_from is None else args.accept_from
        if accept_from == "any":
            accept_from = None
        else:
            socket.inet_aton(accept_from)
        if args.insecure_loopback and args.key_file:
            raise ValueError("--insecure-loopback and --key-file exclude each other (a keyed "
                             "device never accepts the public key): give one of them")
        if args.insecure_loopback:
            for what, host in (("--bind", args.bind), ("--peer", peer[0]),
                               ("--accept-from", accept_from)):
                if host is None or not _is_loopback(host):
                    raise ValueError(f"--insecure-loopback needs loopback addresses; {what} is "
                                     f"{host or 'any'}")
        ring = KeyRing.load(args.key_file) if args.key_file else None
        sup_cfg = load_supervisor_config(args.supervisor_config)
        plant = _make_plant(args.plant_params, args.seed)
    except KeyFileError as exc:
        print(f"bench_device: error: {exc}", file=sys.stderr)
        return 2
    except (ValueError, OSError, KeyError, TypeError, yaml.YAMLError) as exc:
        print(f"bench_device: error: {exc}", file=sys.stderr)
        return 2

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((args.bind, args.port))
    except OSError as exc:
        print(f"bench_device: error: cannot bind UDP {args.bind}:{args.port}: {exc}",
              file=sys.stderr)
        sock.close()
        return 2
    sock.setblocking(False)
    port = sock.getsockname()[1]

    stop = {"flag": False}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # wake select() at once on a signal
    wake_r, wake_w = socket.socketpair()
    wake_r.setblocking(False)
    wake_w.setblocking(False)
    signal.set_wakeup_fd(wake_w.fileno(), warn_on_full_buffer=False)

    clock = time.monotonic
    t0 = clock()
    sup = SafetySupervisor(sup_cfg, now=t0)
    link = DeviceEndpoint(ring, insecure_loopback=args.insecure_loopback)
    dev = BenchDevice(plant, sup, lambda d, a: sock.sendto(d, a), peer, args.rate, now=t0,
                      noise=noise, seed=args.seed, accept_from=accept_from, link=link)
    mode = ("authenticated" if ring is not None else
            "insecure-loopback" if args.insecure_loopback else "monitor-only")
    print(f"bench_device ready port={port} peer={peer[0]}:{peer[1]} rate={args.rate:g} "
          f"link={mode}", flush=True)
    if ring is None and not args.insecure_loopback:
        LOG.warning("no --key-file: set-points, ARM and CLEAR are refused (monitor only)")
    LOG.info("serving on udp %s:%d, telemetry to %s:%d at %g Hz", args.bind, port, *peer,
             args.rate)
    freeze_startup_heap()
    period = 1.0 / args.rate
    next_t = t0 + period
    end_t = t0 + args.duration if args.duration is not None else math.inf
    try:
        while not stop["flag"] and clock() < end_t:
            now = clock()
            if now < next_t:
                ready, _, _ = select.select([sock, wake_r], [], [], next_t - now)
                if wake_r in ready:
                    try:
                        wake_r.recv(64)
                    except BlockingIOError:
                        pass
                if sock in ready:
                    while True:
                        try:
                            data, addr = sock.recvfrom(65535)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:  # e.g. ICMP port unreachable reported late
                            break
                        dev.handle_datagram(data, addr, clock())
                continue
            missed = int((now - next_t) / period)
            if missed:
                dev.note_overrun(missed)
            steps = 1 + min(missed, MAX_CATCH_UP_STEPS - 1)
            next_t += (1 + missed) * period
            dev.tick(now, steps=steps)
    finally:
        dev.shutdown(clock())
        signal.set_wakeup_fd(-1)
        sock.close()
        wake_r.close()
        wake_w.close()
        d = dev.diag().counters
        LOG.info("stopped: state %s, %d steps, %d rx frames, %d crc errors, %d overruns, "
                 "rejected: %d bad tag, %d old session, %d replayed, %d beyond window",
                 sup.state.name, dev.counters["steps"], d["rx_frames"], d["crc_errors"],
                 d["overruns"], d["bad_tag"], d["old_session"], d["replayed"],
                 d["beyond_window"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
