"""ROS 2 lifecycle driver node: bench wire protocol (UDP) <-> the bench interface contract.

``bench_driver`` makes a protocol-speaking bench (``bench_device``, or a real bench with the
same protocol) look exactly like the simulated bench nodes: it publishes the bench_to_controller
topics of ``config/bench_interface.yaml`` from every TELEMETRY frame, forwards
``/dfls/cmd/actuators`` as SETPOINT frames, and gives ROS access to the bench's safety
supervisor (the authority on who may move the engine):

* ``~/arm``, ``~/disarm``, ``~/estop``, ``~/clear_estop`` (std_srvs/Trigger; each waits for the
  device's ACK, bounded by ``request_timeout`` x (1 + ``request_retries``));
* ``/dfls/estop`` (std_msgs/Bool, reliable + transient_local, i.e. latched): ``True`` from
  anyone e-stops the bench; ``False`` does nothing (clearing takes the ``~/clear_estop``
  service, then ``~/arm``). A latched ``True`` also e-stops a driver configured later
  (fail-safe): the e-stop's owner publishes ``False`` to release it before clearing;
* ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, every ``diagnostics_period``): link status
  (session, CRC errors, every rejection class of the link security, sequence gaps, lost frames,
  telemetry timeouts, rejected commands...) and the device's supervisor state and counters from
  its DIAG frames.

The link is authenticated (:mod:`dfls_ros.drivers.link`, docs/bench_protocol.md): the driver
opens a session with the device (HELLO / CHALLENGE / CONFIRM, under a key of ``key_file``, a
0600 file named in the parameters, never the key itself) at configure, again whenever nothing
valid arrived for ``handshake_interval`` and when the key file's active key changes (rotation).
Without ``key_file`` the driver refuses to arm or forward set-points unless
``insecure_loopback`` (loopback addresses only).

Lifecycle: configure (bind the UDP socket, start the receiver thread, create topics and
services) -> activate (publish telemetry, forward commands, allow arming) -> deactivate (disarm
the bench, stop forwarding) -> cleanup (close everything). ``autostart: true`` runs configure
and activate at start. The telemetry watchdog runs on the steady clock (also under
``use_sim_time``): no TELEMETRY frame for ``telemetry_timeout`` -> diagnostics ERROR and a count.
Parameters: ``config/bench_driver.yaml`` (``--ros-args --params-file``), validated at start
(clear error, exit code 2).
"""

from __future__ import annotations

import math
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Bool, Float64MultiArray
from std_srvs.srv import Trigger

from dfls_ros.drivers import protocol as proto
from dfls_ros.drivers.link import DEVICE_TO_HOST, HostEndpoint
from dfls_ros.drivers.link_auth import REJECT_CLASSES, KeyFileError, KeyRing
from dfls_ros.drivers.link_quality import FrameLossWindow
from dfls_ros.drivers.protocol import DeviceState, FrameType, Status, TripReason
from dfls_ros.drivers.sample_clock import SampleClock
from dfls_ros.interface import (
    BenchInterface,
    InterfaceError,
    RejectCounter,
    Rejection,
    load_interface,
)
from dfls_ros.parameters import typed_parameter
from dfls_ros.process import freeze_startup_heap

NODE_NAME = "bench_driver"
__all__ = ["DEVICE_TO_HOST", "BenchDriver", "DeviceLink", "DriverParams", "main"]


# --------------------------------------------------------------------------- contract
# Topic names, types, fields and QoS come from dfls_ros.interface (config/bench_interface.yaml);
# only /dfls/estop, which is not a bench<->controller signal, is defined here.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
TOPIC_CMD = "/dfls/cmd/actuators"
TOPIC_ESTOP = "/dfls/estop"


class _ContractMessages:
    """TELEMETRY payload <-> the contract's messages, through :class:`BenchInterface`."""

    def __init__(self, bi: BenchInterface | None = None) -> None:
        self.bi = bi or load_interface()
        self.topics = [t.name for t in self.bi.by_direction("bench_to_controller")]
        known = {s.name for t in self.topics for s in self.bi.topic(t).signals}
        missing = set(TELEMETRY_SIGNALS) ^ known
        if missing:
            raise InterfaceError(f"bench_to_controller signals do not match the TELEMETRY "
                                 f"frame: {sorted(missing)}")

    def build(self, tel: proto.Telemetry, stamp_ns: int) -> dict[str, Any]:
        values = {name: float(getattr(tel, attr)) for name, attr in TELEMETRY_SIGNALS.items()}
        return {t: self.bi.encode(t, {s.name: values[s.name] for s in self.bi.topic(t).signals},
                                  stamp_ns) for t in self.topics}

    def command(self, msg: Any, rejects: RejectCounter | None = None
                ) -> tuple[float, float] | None:
        """(throttle fraction, fuel kg/s) of a command; None if it does not decode to valid
        signals (:meth:`BenchInterface.decode_checked`; counted in ``rejects``). The device's
        supervisor clamps it to the actuator limits."""
        out = self.bi.decode_checked(TOPIC_CMD, msg)
        if isinstance(out, Rejection):
            if rejects is not None:
                rejects.add(out)
            return None
        return out.signals["throttle_cmd"], out.signals["fuel_flow_cmd"]


#: contract signal name -> Telemetry attribute (SI on both sides)
TELEMETRY_SIGNALS = {
    "engine_speed": "engine_speed", "engine_torque": "engine_torque", "lambda": "lambda_",
    "manifold_pressure": "manifold_pressure", "throttle_actual": "throttle",
    "fuel_flow_actual": "fuel_flow", "thrust": "thrust",
}


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class DriverParams:
    device_host: str = "127.0.0.1"
    device_port: int = proto.DEFAULT_DEVICE_PORT
    local_host: str = "127.0.0.1"
    local_port: int = proto.DEFAULT_HOST_PORT
    telemetry_timeout: float = 0.25  # s (5 periods at 20 Hz)
    request_timeout: float = 0.3  # s per attempt
    request_retries: int = 2
    diagnostics_period: float = 1.0  # s
    autostart: bool = False
    key_file: str = ""  # link key file (mode 0600); "" = no key
    insecure_loopback: bool = False  # no key: still arm / forward (loopback addresses only)
    handshake_interval: float = 1.0  # s: new handshake after this long without a valid frame
    setpoint_copies: int = 3  # SETPOINT frames per command (separate datagrams): a lost one
    #                         costs a control period of the ramp; all copies lost: p^copies
    max_frame_loss: float = 0.4  # device frames lost over frame_loss_window above this:
    #                            the link is degraded, the bench disarmed (link_quality.py)
    frame_loss_window: float = 2.0  # s
    stamp_source: str = "device"  # telemetry stamped with its sample instant (the frame's
    #                             t_ns on the host clock, sample_clock.py) or "arrival"

    def validate(self, key: KeyRing | KeyFileError | None = None) -> DriverParams:
        """Check every value (ValueError naming all bad ones). ``key``: the result of loading
        ``key_file`` already (the ring or its error), so that the file is read once; None:
        load it here."""
        errors = []
        for name in ("device_host", "local_host"):
            try:
                socket.inet_aton(getattr(self, name))
            except OSError:
                errors.append(f"{name} must be an IPv4 address, got {getattr(self, name)!r}")
        if not 0 < self.device_port < 65536:
            errors.append(f"device_port must be 1..65535, got {self.device_port}")
        if not 0 <= self.local_port < 65536:
            errors.append(f"local_port must be 0..65535 (0: any), got {self.local_port}")
        for name in ("telemetry_timeout", "request_timeout", "diagnostics_period",
                     "handshake_interval"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 < v <= 60.0):
                errors.append(f"{name} must be in (0, 60] s, got {v}")
        if not 0 <= self.request_retries <= 10:
            errors.append(f"request_retries must be 0..10, got {self.request_retries}")
        if not 1 <= self.setpoint_copies <= 4:
            errors.append(f"setpoint_copies must be 1..4, got {self.setpoint_copies}")
        if not (math.isfinite(self.max_frame_loss) and 0.0 < self.max_frame_loss < 1.0):
            errors.append(f"max_frame_loss must be in (0, 1), got {self.max_frame_loss}")
        if not (math.isfinite(self.frame_loss_window) and 0.5 <= self.frame_loss_window <= 60):
            errors.append(f"frame_loss_window must be in [0.5, 60] s, got "
                          f"{self.frame_loss_window}")
        if self.stamp_source not in ("device", "arrival"):
            errors.append(f"stamp_source must be 'device' or 'arrival', got "
                          f"{self.stamp_source!r}")
        if self.key_file:
            if key is None:
                try:
                    KeyRing.load(self.key_file)
                except KeyFileError as exc:
                    errors.append(str(exc))
            elif isinstance(key, KeyFileError):
                errors.append(str(key))
        if self.insecure_loopback and not (self.device_host.startswith("127.")
                                           and self.local_host.startswith("127.")):
            errors.append("insecure_loopback needs loopback device_host and local_host, got "
                          f"{self.device_host} / {self.local_host}")
        if errors:
            raise ValueError("; ".join(errors))
        return self


PARAM_NAMES = tuple(DriverParams.__dataclass_fields__)


def _coerce_params(values: dict[str, Any]) -> DriverParams:
    """Type-check parameter values (dfls_ros.parameters: an int accepted for a float) ->
    DriverParams (not validated)."""
    defaults = DriverParams()
    return DriverParams(**{name: typed_parameter(name, v, getattr(defaults, name))
                           for name, v in values.items()})


# --------------------------------------------------------------------------- UDP link
class DeviceLink:
    """UDP socket + receiver thread + request/ACK matching (no ROS; used by the node)."""

    def __init__(self, params: DriverParams,
                 on_telemetry: Callable[[proto.Frame], None],
                 on_diag: Callable[[proto.Frame], None],
                 ring: KeyRing | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.params = params
        self.clock_ns = clock_ns  # the steady clock (injected in tests)
        self.device = (params.device_host, params.device_port)
        self._on_telemetry = on_telemetry
        self._on_diag = on_diag
        self.endpoint = HostEndpoint(ring if ring is not None else KeyRing.insecure(),
                                     clock_ns=clock_ns, switch_over_s=params.handshake_interval)
        self.decoder = self.endpoint.decoder
        self.lock = threading.Lock()
        self._acks: dict[tuple[int, int], proto.Ack] = {}
        self._ack_cv = threading.Condition(self.lock)
        self.counters = {"foreign_datagrams": 0, "tx_errors": 0, "rx_datagrams": 0}
        self._last_hello = -math.inf
        self.last_latency_s = math.nan  # one-way, meaningful only on one host
        self.max_latency_s = 0.0
        # the sample instant of a TELEMETRY frame on the host's steady clock: its t_ns through
        # the minimum-delay filter (sample_clock.py); valid during the on_telemetry callback
        self.sample_clock = SampleClock()
        self._clock_session: int | None = None
        self.last_sample_ns = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:
            pass  # keep the default buffer
        try:
            self.sock.bind((params.local_host, params.local_port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.local_port = self.sock.getsockname()[1]
        self._stop_r, self._stop_w = socket.socketpair()
        self._thread = threading.Thread(target=self._rx_loop, name="bench_link_rx",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        try:
            self._stop_w.send(b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for s in (self.sock, self._stop_r, self._stop_w):
            s.close()

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.device)
        except OSError:
            with self.lock:
                self.counters["tx_errors"] += 1

    def send(self, ftype: FrameType, payload: proto.Payload | None = None
             ) -> tuple[int, int] | None:
        """Send one frame in the current session: (session id, seq), or None (no session)."""
        with self.lock:
            out = self.endpoint.encode(ftype, payload)
            sid = self.endpoint.session.sid if self.endpoint.session is not None else 0
        if out is None:
            return None
        self._sendto(out[1])
        return sid, out[0]

    @property
    def session_id(self) -> int | None:
        s = self.endpoint.session
        return s.sid if s is not None else None

    def maintain(self, now: float | None = None) -> None:
        """Key reload and handshakes (called periodically): a HELLO when there is no session,
        when no valid frame of the current session arrived for ``handshake_interval`` (frames
        of the previous one do not count: a new session the device never took up is
        replaced) or when the active key changed; at most one per ``handshake_interval``."""
        now = self.clock_ns() * 1e-9 if now is None else now
        ivl = self.params.handshake_interval
        with self.lock:
            self.endpoint.reload_keys()
            last = self.endpoint.last_current_ns
            alive = last is not None and now - last * 1e-9 <= ivl
            due = self.endpoint.needs_new_session() or not alive
            if not due or now - self._last_hello < ivl:
                return
            self._last_hello = now
            data = self.endpoint.hello()
        self._sendto(data)

    def request(self, ftype: FrameType) -> proto.Ack | None:
        """Send a request frame, wait for its ACK (retrying); None if the device is silent, and
        at once if there is no session (nothing can be sent)."""
        for _ in range(1 + self.params.request_retries):
            key = self.send(ftype)
            if key is None:
                return None
            deadline = time.monotonic() + self.params.request_timeout
            with self._ack_cv:
                while key not in self._acks:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._ack_cv.wait(left)
                ack = self._acks.pop(key, None) if key is not None else None
            if ack is not None:
                return ack
        return None

    def _rx_loop(self) -> None:
        while True:
            try:
                ready, _, _ = select.select([self.sock, self._stop_r], [], [], 0.5)
            except (OSError, ValueError):
                return
            if self._stop_r in ready:
                return
            if self.sock not in ready:
                continue
            while True:
                try:
                    data, addr = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                self._handle(data, addr)

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        if addr[1] != self.device[1] or (addr[0] != self.device[0]
                                         and self.device[0] != "0.0.0.0"):
            with self.lock:
                self.counters["foreign_datagrams"] += 1
            return
        now_ns = self.clock_ns()
        confirm = None
        with self.lock:
            self.counters["rx_datagrams"] += 1
            frames = self.decoder.feed_datagram(data)
            for f in frames:
                if f.type == FrameType.CHALLENGE:
                    confirm = self.endpoint.accept_challenge(f.payload)
        if confirm is not None:
            self._sendto(confirm)
        for f in frames:
            if f.late and f.type in (FrameType.TELEMETRY, FrameType.DIAG):
                continue  # older than what was published already (counted: late_frames)
            if f.type == FrameType.TELEMETRY:
                lat = (now_ns - f.t_ns) * 1e-9
                self.last_latency_s = lat
                if 0 <= lat < 10.0:
                    self.max_latency_s = max(self.max_latency_s, lat)
                if f.session != self._clock_session:  # a new session: maybe a new device clock
                    self._clock_session = f.session
                    self.sample_clock.reset()
                self.last_sample_ns = now_ns - self.sample_clock.excess_ns(f.t_ns, now_ns)
                self._on_telemetry(f)
            elif f.type == FrameType.DIAG:
                self._on_diag(f)
            elif f.type == FrameType.ACK:
                with self._ack_cv:
                    self._acks[(f.session, f.payload.acked_seq)] = f.payload
                    if len(self._acks) > 64:  # answers nobody waits for any more
                        for k in list(self._acks)[:-64]:
                            del self._acks[k]
                    self._ack_cv.notify_all()


# --------------------------------------------------------------------------- node
class BenchDriver(LifecycleNode):
    """Lifecycle node translating the bench protocol to the bench interface contract."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        defaults = DriverParams()
        dyn = ParameterDescriptor(dynamic_typing=True)
        for name in PARAM_NAMES:
            self.declare_parameter(name, getattr(defaults, name), dyn)
        self.params = _coerce_params({n: self.get_parameter(n).value for n in PARAM_NAMES})
        # the key file is read here; a missing, open (group/world) or malformed one leaves no
        # key (nothing moves) and is a parameter error in validate() (exit 2 from main)
        self.key_error: KeyFileError | None = None
        try:
            self.ring = KeyRing.load(self.params.key_file) if self.params.key_file else None
        except KeyFileError as exc:
            self.ring, self.key_error = None, exc
        self.may_move = self.ring is not None or (self.params.insecure_loopback
                                                  and not self.params.key_file)
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._device_stamps = self.params.stamp_source == "device" and not bool(
            self.get_parameter("use_sim_time").value)
        self._contract = _ContractMessages()
        self._rejects = RejectCounter(self.get_logger().warning)
        self._link: DeviceLink | None = None
        self._pubs: dict[str, Any] = {}
        self._entities: list[Any] = []
        self._active = False
        self._lock = threading.Lock()
        self._reset_stats()

    def _reset_stats(self) -> None:
        self.stats = {
            "telemetry_frames": 0, "telemetry_timeouts": 0, "telemetry_invalid": 0,
            "commands_forwarded": 0, "commands_rejected": 0, "commands_while_inactive": 0,
            "estop_requests": 0, "requests_unanswered": 0, "commands_unauthenticated": 0,
            "commands_no_session": 0, "estop_not_delivered": 0, "link_degradations": 0,
            "commands_while_degraded": 0,
        }
        p = self.params
        self._loss = FrameLossWindow(p.frame_loss_window, p.max_frame_loss) \
            if 0.0 < p.max_frame_loss < 1.0 and p.frame_loss_window > 0 else None
        self._loss_session: int | None = None
        self._estop_undelivered = False  # an e-stop found no session (cleared by an ESTOP ACK)
        self._last_tel_steady: float | None = None
        self._tel_lost = True
        self._last_status = 0
        self._device_diag: proto.Diag | None = None

    def unknown_parameter_overrides(self) -> list[str]:
        """Names given in the params file / command line that this node does not declare."""
        overrides = getattr(self, "_parameter_overrides", {}) or {}
        known = set(PARAM_NAMES) | {"use_sim_time", "start_type_description_service"}
        return sorted(n for n in overrides if n not in known and not n.startswith("qos_"))

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        p = self.params
        try:
            self._link = DeviceLink(p, self._on_telemetry, self._on_diag, self.ring)
        except OSError as exc:
            self.get_logger().error(
                f"cannot bind UDP {p.local_host}:{p.local_port}: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._reset_stats()
        bi = self._contract.bi
        for topic in self._contract.topics:
            self._pubs[topic] = self.create_lifecycle_publisher(bi.msg_type(topic), topic,
                                                                bi.qos(topic))
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._entities = [
            self._diag_pub,
            self.create_subscription(Float64MultiArray, TOPIC_CMD, self._on_command,
                                     bi.qos(TOPIC_CMD)),
            self.create_subscription(Bool, TOPIC_ESTOP, self._on_estop_topic, LATCHED_QOS),
            self.create_service(Trigger, "~/arm", self._srv(FrameType.ARM)),
            self.create_service(Trigger, "~/disarm", self._srv(FrameType.DISARM)),
            self.create_service(Trigger, "~/estop", self._srv(FrameType.ESTOP)),
            self.create_service(Trigger, "~/clear_estop", self._srv(FrameType.CLEAR)),
            self.create_timer(min(0.05, p.telemetry_timeout / 2), self._watchdog,
                              clock=self.steady),
            self.create_timer(p.diagnostics_period, self._publish_diagnostics,
                              clock=self.steady),
        ]
        self._link.maintain()  # the first HELLO
        mode = ("authenticated, key file " + p.key_file if self.ring is not None else
                "NOT authenticated (insecure_loopback)" if p.insecure_loopback else
                "NOT authenticated: no key_file, set-points and arming refused")
        self.get_logger().info(
            f"configured: udp {p.local_host}:{self._link.local_port} <-> device "
            f"{p.device_host}:{p.device_port}; link {mode}")
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        with self._lock:
            self._active = True
        self.get_logger().info("active: publishing telemetry, forwarding commands")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        with self._lock:
            self._active = False
        self._disarm_device("deactivate")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._active:
            self._active = False
            self._disarm_device("shutdown")
        self._teardown()
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False
        self._disarm_device("error")
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def shutdown_link(self, why: str) -> None:
        """Disarm the bench if active, then release the socket and ROS entities."""
        if self._active:
            self._active = False
            self._disarm_device(why)
        self._teardown()

    def _teardown(self) -> None:
        for ent in self._entities:
            destroy = {
                "Subscription": self.destroy_subscription, "Service": self.destroy_service,
                "Timer": self.destroy_timer, "Publisher": self.destroy_publisher,
            }.get(type(ent).__name__)
            if destroy is not None:
                destroy(ent)
        self._entities = []
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        self._pubs = {}
        if self._link is not None:
            self._link.close()
            self._link = None

    def _disarm_while_degraded(self, attempts: int = 10) -> None:
        """DISARM until the device acknowledges it (a lossy link may lose the first requests)
        or the link is restored; at most ``attempts`` requests (each with its retries)."""
        for _ in range(attempts):
            if self._loss is None or not self._loss.degraded or self._link is None:
                return
            if self._disarm_device("link degraded"):
                return

    def _disarm_device(self, why: str) -> bool:
        """DISARM; True if the device acknowledged it."""
        link = self._link
        if link is None:
            return False
        ack = link.request(FrameType.DISARM)
        if ack is None:
            with self._lock:
                self.stats["requests_unanswered"] += 1
            self.get_logger().warning(f"{why}: device did not acknowledge DISARM")
            return False
        self.get_logger().info(f"{why}: device disarmed "
                               f"(state {_code_name(DeviceState, ack.state)})")
        return True

    # ------------------------------------------------------------------ link callbacks
    def _count_frame(self, frame: proto.Frame) -> None:
        """A device frame for the loss window (lock held); a new session starts it anew."""
        if self._loss is None:
            return
        if frame.session != self._loss_session:
            self._loss_session = frame.session
            self._loss.reset()
        self._loss.add(time.monotonic(), frame.seq)

    def _on_telemetry(self, frame: proto.Frame) -> None:
        tel: proto.Telemetry = frame.payload
        with self._lock:
            self._count_frame(frame)
            self.stats["telemetry_frames"] += 1
            self._last_tel_steady = time.monotonic()
            if self._tel_lost and self.stats["telemetry_frames"] > 1:
                self.get_logger().info("telemetry restored")
            self._tel_lost = False
            self._last_status = tel.status
            finite = all(math.isfinite(v) for v in (
                tel.engine_speed, tel.engine_torque, tel.lambda_, tel.thrust,
                tel.manifold_pressure, tel.throttle, tel.fuel_flow))
            if not finite:
                self.stats["telemetry_invalid"] += 1  # passed on: the controller judges
            active = self._active
        if not active:
            return
        stamp = self.get_clock().now().nanoseconds
        link = self._link
        if self._device_stamps and link is not None:
            # the sample's instant, not its arrival: the link's excess delay taken off (not
            # under use_sim_time: a wall-clock delay is no part of sim time)
            stamp -= max(0, link.clock_ns() - link.last_sample_ns)
        msgs = self._contract.build(tel, stamp)
        for topic, msg in msgs.items():
            pub = self._pubs.get(topic)
            if pub is not None:
                pub.publish(msg)

    def _on_diag(self, frame: proto.Frame) -> None:
        with self._lock:
            self._count_frame(frame)
            self._device_diag = frame.payload

    # ------------------------------------------------------------------ ROS callbacks
    def _on_command(self, msg: Float64MultiArray) -> None:
        with self._lock:
            cmd = self._contract.command(msg, self._rejects)
            if cmd is None:
                self.stats["commands_rejected"] += 1
                return
            if not self._active or self._link is None:
                self.stats["commands_while_inactive"] += 1
                return
            if not self.may_move:
                self.stats["commands_unauthenticated"] += 1
                return
            if self._loss is not None and self._loss.degraded:  # the device's watchdog idles
                self.stats["commands_while_degraded"] += 1      # it, whatever DISARM does
                return
            link = self._link
        # the same set-point in ``setpoint_copies`` frames, each its own sequence number and
        # tag (the device applies the first to arrive; a copy re-applies the same value, a
        # reordered older frame is dropped as late)
        sp = proto.Setpoint(cmd[0], cmd[1])
        if link.send(FrameType.SETPOINT, sp) is None:
            with self._lock:
                self.stats["commands_no_session"] += 1
            return
        for _ in range(self.params.setpoint_copies - 1):
            link.send(FrameType.SETPOINT, sp)
        with self._lock:
            self.stats["commands_forwarded"] += 1

    def _on_estop_topic(self, msg: Bool) -> None:
        if not msg.data:
            return
        self.stats["estop_requests"] += 1
        self.get_logger().warning(f"e-stop requested on {TOPIC_ESTOP}")
        link = self._link
        if link is None or link.send(FrameType.ESTOP) is None:  # immediately, then confirmed
            self._estop_not_delivered(f"{TOPIC_ESTOP}: " + (
                "driver not configured" if link is None else "no session with the device"))
            return

        def confirm() -> None:
            ack = link.request(FrameType.ESTOP)
            if ack is None:
                self.stats["requests_unanswered"] += 1
                self.get_logger().error("device did not acknowledge ESTOP")
            else:
                self._estop_undelivered = False

        threading.Thread(target=confirm, name="estop_confirm", daemon=True).start()

    def _srv(self, ftype: FrameType) -> Callable[[Any, Any], Any]:
        def handler(request: Trigger.Request, response: Trigger.Response) -> Any:
            link = self._link
            if link is None:
                response.success, response.message = False, "driver not configured"
                return response
            if ftype == FrameType.ARM and not self._active:
                response.success, response.message = False, "driver not active: not arming"
                return response
            if ftype == FrameType.ARM and not self.may_move:
                response.success, response.message = False, (
                    "no key_file: the link is not authenticated, the bench refuses set-points "
                    "(set key_file, or insecure_loopback on loopback)")
                return response
            if ftype == FrameType.ARM and self._tel_lost:
                response.success, response.message = False, "no telemetry: not arming"
                return response
            if ftype == FrameType.ARM and self._loss is not None and self._loss.degraded:
                response.success, response.message = False, (
                    f"link degraded (more than {100 * self.params.max_frame_loss:.0f} % of "
                    f"the device's frames lost): not arming")
                return response
            if link.session_id is None:
                response.success, response.message = False, (
                    f"{ftype.name}: no session with the device (handshake unanswered)")
                if ftype == FrameType.ESTOP:
                    self._estop_not_delivered(f"~/estop: {response.message}")
                return response
            if ftype == FrameType.ESTOP:
                self.stats["estop_requests"] += 1
            ack = link.request(ftype)
            if ack is None:
                self.stats["requests_unanswered"] += 1
                response.success = False
                response.message = f"{ftype.name}: no ACK from device"
            else:
                response.success = bool(ack.accepted)
                response.message = (f"{ftype.name} {'accepted' if ack.accepted else 'refused'}"
                                    f"; state {_code_name(DeviceState, ack.state)}")
                if not ack.accepted:
                    response.message += f"; reason {_code_name(TripReason, ack.reason)}"
                if ftype == FrameType.ESTOP:
                    self._estop_undelivered = False
            # (rclpy loggers need one severity per call site)
            if response.success:
                self.get_logger().info(f"~/{ftype.name.lower()}: {response.message}")
            else:
                self.get_logger().warning(f"~/{ftype.name.lower()}: {response.message}")
            return response

        return handler

    def _estop_not_delivered(self, why: str) -> None:
        """An e-stop that could not be sent: counted, logged, the link status ERROR until an
        e-stop is acknowledged."""
        self.stats["estop_not_delivered"] += 1
        self._estop_undelivered = True
        self.get_logger().error(f"e-stop NOT delivered to the bench: {why}")

    # ------------------------------------------------------------------ watchdog, diagnostics
    def _watchdog(self) -> None:
        link = self._link
        if link is not None:
            link.maintain()
        with self._lock:
            last = self._last_tel_steady
            now = time.monotonic()
            lost = last is None or now - last > self.params.telemetry_timeout
            if lost and not self._tel_lost:
                self._tel_lost = True
                self.stats["telemetry_timeouts"] += 1
                self.get_logger().error(
                    f"telemetry lost: nothing for {self.params.telemetry_timeout:.3f} s")
            event = self._loss.update(now) if self._loss is not None else None
            loss = self._loss.loss(now) if event else None
            if event == "degraded":
                self.stats["link_degradations"] += 1
        if event == "degraded":
            self.get_logger().error(
                f"link degraded: {100 * (loss or 0):.0f} % of the device's frames lost over "
                f"{self.params.frame_loss_window:g} s (max "
                f"{100 * self.params.max_frame_loss:.0f} %): disarming the bench")
            # off the executor thread: the request waits for its ACK (with retries)
            threading.Thread(target=self._disarm_while_degraded, name="degraded_disarm",
                             daemon=True).start()
        elif event == "restored":
            self.get_logger().info(
                f"link quality restored ({100 * (loss or 0):.0f} % lost): the bench stays "
                "disarmed until ~/arm")

    def diagnostics_status(self) -> list[DiagnosticStatus]:
        link = self._link
        with self._lock:
            stats = dict(self.stats)
            lost = self._tel_lost
            status = self._last_status
            ddiag = self._device_diag
            age = (time.monotonic() - self._last_tel_steady
                   if self._last_tel_steady is not None else math.inf)
            degraded = self._loss is not None and self._loss.degraded
            loss = self._loss.loss(time.monotonic()) if self._loss is not None else None
        dec = link.decoder.stats.as_dict() if link is not None else {}
        lnk = dict(link.counters) if link is not None else {}
        st = DiagnosticStatus()
        st.name = f"{self.get_name()}: link"
        p = self.params
        st.hardware_id = f"udp://{p.device_host}:{p.device_port}"
        dev_state = _state_from_status(status)
        if link is None:
            st.level, st.message = DiagnosticStatus.STALE, "not configured"
        elif self._estop_undelivered:
            st.level, st.message = DiagnosticStatus.ERROR, "e-stop not delivered (no session)"
        elif link.session_id is None:
            st.level, st.message = DiagnosticStatus.ERROR, "no session with the device"
        elif lost:
            st.level, st.message = DiagnosticStatus.ERROR, "telemetry lost"
        elif degraded:
            st.level, st.message = DiagnosticStatus.ERROR, "link degraded (frames lost)"
        elif dev_state == DeviceState.FAULT:
            st.level, st.message = DiagnosticStatus.ERROR, "bench tripped (FAULT)"
        elif dev_state == DeviceState.ESTOP:
            st.level, st.message = DiagnosticStatus.WARN, "bench e-stop latched"
        else:
            st.level, st.message = DiagnosticStatus.OK, f"bench {dev_state.name}"
        values: dict[str, Any] = {
            "lifecycle_active": self._active, "device_state": dev_state.name,
            "status_bits": _status_names(status), "telemetry_age_s": f"{age:.3f}",
            "latency_last_ms": f"{1e3 * link.last_latency_s:.3f}" if link else "nan",
            "latency_max_ms": f"{1e3 * link.max_latency_s:.3f}" if link else "nan",
            "authenticated": self.ring is not None,
            "key_id": (link.endpoint.session.keys.key_id
                       if link is not None and link.endpoint.session is not None else "none"),
            "session": f"{link.session_id:08x}" if link and link.session_id else "none",
            "link_degraded": degraded,
            "frame_loss_window_pct": "nan" if loss is None else f"{100 * loss:.1f}",
            "stamp_source": "device" if self._device_stamps else "arrival",
            "stamp_excess_last_ms": (f"{1e-6 * link.sample_clock.last_excess_ns:.3f}"
                                     if link else "nan"),
            "stamp_excess_max_ms": (f"{1e-6 * link.sample_clock.max_excess_seen_ns:.3f}"
                                    if link else "nan"),
        }
        values.update(stats)
        with self._lock:
            values.update(self._rejects.diagnostics())
        values.update({k: dec[k] for k in ("rx_frames", "crc_errors", "bad_version",
                                           "bad_length", "unknown_type", "resyncs",
                                           "garbage_bytes", "truncated", "seq_gaps",
                                           "frames_lost", *REJECT_CLASSES, "late_frames")
                       if k in dec})
        values.update(lnk)
        if link is not None:
            values.update({k: v for k, v in link.endpoint.counters.items()})
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        out = [st]
        if ddiag is not None:
            ds = DiagnosticStatus()
            ds.name = f"{self.get_name()}: device supervisor"
            ds.hardware_id = st.hardware_id
            dstate = DeviceState(ddiag.state) if ddiag.state in DeviceState._value2member_map_ \
                else DeviceState.FAULT
            ds.level = {DeviceState.FAULT: DiagnosticStatus.ERROR,
                        DeviceState.ESTOP: DiagnosticStatus.WARN}.get(dstate,
                                                                      DiagnosticStatus.OK)
            trip = (TripReason(ddiag.last_trip).name
                    if ddiag.last_trip in TripReason._value2member_map_ else str(ddiag.last_trip))
            ds.message = f"{dstate.name} (last trip {trip})"
            ds.values = [KeyValue(key="state", value=dstate.name),
                         KeyValue(key="last_trip", value=trip)] + [
                KeyValue(key=f"device_{k}", value=str(v)) for k, v in ddiag.counters.items()]
            out.append(ds)
        return out

    def _publish_diagnostics(self) -> None:
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = self.diagnostics_status()
        self._diag_pub.publish(arr)


def _state_from_status(status: int) -> DeviceState:
    s = Status(status & 0xFFFFFFFF)
    if s & Status.ESTOP:
        return DeviceState.ESTOP
    if s & Status.FAULT:
        return DeviceState.FAULT
    if s & Status.ARMED:
        return DeviceState.ARMED
    return DeviceState.DISARMED


def _code_name(enum: type[DeviceState] | type[TripReason], code: int) -> str:
    """The name of a device state / trip reason code, ``unknown(<n>)`` for a code this driver
    does not know (a newer device): never an exception in a service callback."""
    member = enum._value2member_map_.get(code)
    return member.name if member is not None else f"unknown({code})"


def _status_names(status: int) -> str:
    return "|".join(f.name for f in Status if status & f) or "0"


def main(args: list[str] | None = None) -> int:
    """Console entry point: parse ROS args, validate parameters, spin until SIGINT/SIGTERM."""
    # Own signal handling (not rclpy's): the context must stay valid until the bench is
    # disarmed and the node torn down, so that this is logged and done cleanly.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node: BenchDriver | None = None
    code = 0
    try:
        try:
            node = BenchDriver()
            node.params.validate(node.key_error or node.ring)
            unknown = node.unknown_parameter_overrides()
            if unknown:
                raise ValueError(f"unknown parameter(s) for {NODE_NAME}: {', '.join(unknown)}"
                                 f" (known: {', '.join(PARAM_NAMES)})")
        except (ValueError, TypeError, ParameterException) as exc:
            what = "bench interface" if isinstance(exc, InterfaceError) else "parameters"
            msg = f"{NODE_NAME}: invalid {what}: {exc}"
            if node is not None:
                node.get_logger().fatal(msg)
            print(msg, file=sys.stderr)
            return 2
        if node.params.autostart:
            node.trigger_configure()
            if node._link is None:
                node.get_logger().fatal("autostart: configure failed")
                return 1
            node.trigger_activate()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        freeze_startup_heap()
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            try:
                node.shutdown_link("exit")
            except Exception as exc:  # noqa: BLE001 - best effort on the way out
                print(f"{NODE_NAME}: error during shutdown: {exc}", file=sys.stderr)
                code = 1
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
