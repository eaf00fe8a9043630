"""bench_device + bench_driver as real processes: real UDP, real DDS (isolated domain per test).

Covers: device arguments, arming gate, e-stop latch, command watchdog and protocol fuzz on the
device's UDP port; the driver's parameter validation, lifecycle transitions, arming / e-stop
through its services and topic, and link loss (a UDP proxy in the test cuts the wire) -> the
device in its safe state within its watchdog time, re-arming needed after the link returns.
Every wait is bounded; the device's frames carry its CLOCK_MONOTONIC, which on one host is the
test's ``time.monotonic`` too, so timing is judged on the device's own timestamps.
"""

from __future__ import annotations

import random
import select
import socket
import sys
import threading
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import pytest
from proc_utils import output, start_process, stop_process, wait_for

from dfls_ros.drivers import protocol as p
from dfls_ros.drivers.link import HostEndpoint
from dfls_ros.drivers.link_auth import KeyRing, write_key_file
from dfls_ros.drivers.protocol import DeviceState, FrameType, Status

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
SAFE_THROTTLE = 0.05
WATCHDOG = 0.5  # s, device command timeout (SupervisorConfig default)
PERIOD = 0.05  # s, device at 20 Hz
DIAG_OK, DIAG_ERROR = b"\x00", b"\x02"  # diagnostic_msgs/DiagnosticStatus levels (byte)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def link_key(tmp_path: Path) -> Path:
    """A fresh 0600 link key file for device and host (what dfls-bench makes per run)."""
    return write_key_file(tmp_path / "link.key")


@pytest.fixture
def sup_config(tmp_path: Path) -> Path:
    """Supervisor limits for these tests: the plant calibration must not trip lambda here."""
    f = tmp_path / "supervisor.yaml"
    f.write_text("supervisor:\n  lambda_min: 0.01\n  lambda_max: 100.0\n")
    return f


def start_device(env: dict[str, str] | None, peer_port: int, sup_cfg: Path, key: Path,
                 *extra: str):
    proc = start_process([PY, "-m", "dfls_ros.drivers.bench_device", "--port", "0",
                          "--peer", f"127.0.0.1:{peer_port}", "--supervisor-config",
                          str(sup_cfg), "--key-file", str(key), *extra], env=env, cwd=ROOT)

    def ready() -> int | None:
        out, _ = output(proc)
        for line in out.splitlines():
            if line.startswith("bench_device ready port="):
                return int(line.split("port=")[1].split()[0])
        assert proc.poll() is None, f"bench_device died: {output(proc)}"
        return None

    port = wait_for(ready, 20.0, message=lambda: f"bench_device ready line: {output(proc)}")
    return proc, port


class UdpHost:
    """The test playing the host side of the protocol on its own socket (the same
    :class:`HostEndpoint` as bench_driver: handshake, tags, replay window)."""

    def __init__(self, device_port: int, key: Path, sock: socket.socket | None = None) -> None:
        self.sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if sock is None:
            self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.device = ("127.0.0.1", device_port)
        self.link = HostEndpoint(KeyRing.load(key))
        self.dec = self.link.decoder
        self.telemetry: list[p.Frame] = []
        self.diag: list[p.Frame] = []
        self.acks: dict[int, p.Ack] = {}

    def close(self) -> None:
        self.sock.close()

    def connect(self, timeout: float = 20.0) -> None:
        """Open a session (HELLO, resent each second) and wait for its first telemetry."""
        last = [-1.0]

        def hello() -> None:
            if time.monotonic() - last[0] >= 1.0:
                last[0] = time.monotonic()
                self.sock.sendto(self.link.hello(), self.device)

        self.until(lambda: self.link.session is not None and any(
            f.session == self.link.session.sid for f in self.telemetry), timeout,
            "session and telemetry", each=hello)

    def send(self, ftype: FrameType, payload=None) -> tuple[int, float]:
        seq, data = self.link.encode(ftype, payload)
        self.sock.sendto(data, self.device)
        return seq, time.monotonic()

    def valid_frame(self, ftype: FrameType, payload=None) -> bytes:
        """A frame of the session with the next sequence number, without using it up."""
        s = self.link.session
        return p.encode_frame(ftype, s.tx_seq, time.monotonic_ns(), payload, session=s.sid,
                              key=s.tx_key)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.device)

    def pump(self, timeout: float) -> None:
        ready, _, _ = select.select([self.sock], [], [], timeout)
        while ready:
            data, _ = self.sock.recvfrom(65535)
            for f in self.dec.feed_datagram(data):
                if f.type == FrameType.CHALLENGE:
                    self.sock.sendto(self.link.accept_challenge(f.payload), self.device)
                elif f.type == FrameType.TELEMETRY:
                    self.telemetry.append(f)
                elif f.type == FrameType.DIAG:
                    self.diag.append(f)
                elif f.type == FrameType.ACK:
                    self.acks[f.payload.acked_seq] = f.payload
            ready, _, _ = select.select([self.sock], [], [], 0)

    def until(self, pred: Callable[[], object], timeout: float, msg: str,
              each: Callable[[], None] | None = None, every: float = 0.1):
        """Pump until ``pred()`` is truthy; call ``each`` every ``every`` s (e.g. commands)."""
        deadline = time.monotonic() + timeout
        next_each = 0.0
        while True:
            if each is not None and time.monotonic() >= next_each:
                each()
                next_each = time.monotonic() + every
            v = pred()
            if v:
                return v
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"timed out after {timeout} s: {msg}")
            self.pump(min(left, 0.02))

    def request(self, ftype: FrameType, timeout: float = 5.0) -> p.Ack:
        seq, _ = self.send(ftype)
        return self.until(lambda: self.acks.get(seq), timeout, f"ACK of {ftype.name}")

    def last(self) -> p.Telemetry:
        self.until(lambda: self.telemetry, 10.0, "telemetry")
        return self.telemetry[-1].payload


def _state(status: int) -> DeviceState:
    s = Status(status)
    for bit, st in ((Status.ESTOP, DeviceState.ESTOP), (Status.FAULT, DeviceState.FAULT),
                    (Status.ARMED, DeviceState.ARMED)):
        if s & bit:
            return st
    return DeviceState.DISARMED


# ============================================================================ device only
@pytest.mark.integration
def test_device_bad_arguments_exit_2(tmp_path: Path):
    bad_sup = tmp_path / "bad.yaml"
    bad_sup.write_text("comand_timeout: 0.5\n")
    open_key = write_key_file(tmp_path / "open.key")
    open_key.chmod(0o644)
    for args in (["--rate", "0"], ["--peer", "nohost:1"], ["--peer", "127.0.0.1:70000"],
                 ["--supervisor-config", str(bad_sup)], ["--noise-thrust", "-1"],
                 ["--key-file", str(open_key)],
                 ["--insecure-loopback", "--bind", "0.0.0.0"]):
        proc = start_process([PY, "-m", "dfls_ros.drivers.bench_device", "--port", "0",
                              *args], cwd=ROOT)
        try:
            proc.wait(timeout=30)
        finally:
            stop_process(proc)
        assert proc.returncode == 2, (args, output(proc))
        assert "error" in output(proc)[1]
        if "--key-file" in args:
            assert "group/others" in output(proc)[1]
        if "--insecure-loopback" in args:
            assert "needs loopback" in output(proc)[1]


@pytest.mark.realtime
@pytest.mark.timeout(60)
@pytest.mark.integration
def test_device_arming_gate_estop_watchdog_over_udp(sup_config: Path, link_key: Path):
    host = UdpHost(0, link_key)
    proc, port = start_device(None, host.port, sup_config, link_key)
    host.device = ("127.0.0.1", port)
    try:
        host.connect()
        # telemetry at a fixed rate, consecutive sequence numbers, safe and disarmed
        host.until(lambda: len(host.telemetry) >= 10, 10.0, "10 telemetry frames")
        # one sequence for all frame types (TELEMETRY and DIAG here): no gaps on loopback
        assert host.dec.stats.seq_gaps == 0 and host.dec.stats.rx_frames >= 10
        dts = [(b.t_ns - a.t_ns) * 1e-9 for a, b in zip(host.telemetry, host.telemetry[1:],
                                                       strict=False)]
        assert sum(dts) / len(dts) == pytest.approx(PERIOD, rel=0.3)
        tel = host.last()
        assert _state(tel.status) == DeviceState.DISARMED and tel.throttle == SAFE_THROTTLE

        # arming gate: set-points are ignored while disarmed
        n0 = len(host.telemetry)

        def cmd():
            host.send(FrameType.SETPOINT, p.Setpoint(0.5, 0.003))

        host.until(lambda: len(host.telemetry) >= n0 + 10, 5.0, "telemetry", each=cmd)
        assert all(f.payload.throttle == SAFE_THROTTLE for f in host.telemetry[n0:])

        ack = host.request(FrameType.ARM)
        assert ack.accepted and ack.state == DeviceState.ARMED
        host.until(lambda: host.last().throttle == 0.5, 5.0, "throttle slews to 0.5",
                   each=cmd)
        # slewed, not jumped: rate limit 1.0 /s -> at most 0.05 per 50 ms frame (+ catch-up)
        thr = [f.payload.throttle for f in host.telemetry[n0:]]
        assert max(b - a for a, b in zip(thr, thr[1:], strict=False)) <= 1.0 * 5 * PERIOD

        # e-stop: safe at once, latched, arming refused until CLEAR
        seq, t_estop = host.send(FrameType.ESTOP)
        host.until(lambda: host.acks.get(seq), 5.0, "ESTOP ack")
        first = host.until(lambda: next((f for f in host.telemetry
                                         if f.t_ns * 1e-9 > t_estop), None), 5.0, "frame")
        # every frame stamped after the device handled ESTOP shows the safe set-point
        host.until(lambda: len([f for f in host.telemetry if f.seq > first.seq]) >= 3, 5.0,
                   "frames after e-stop", each=cmd)
        after = [f.payload for f in host.telemetry if f.seq > first.seq]
        assert all(t.throttle == SAFE_THROTTLE and _state(t.status) == DeviceState.ESTOP
                   for t in after)
        refused = host.request(FrameType.ARM)
        assert not refused.accepted and refused.reason == p.TripReason.LATCHED
        disarm = host.request(FrameType.DISARM)
        assert disarm.state == DeviceState.ESTOP  # disarm does not clear the latch
        clear = host.request(FrameType.CLEAR)
        assert clear.accepted and clear.state == DeviceState.DISARMED

        # command watchdog: stop sending -> safe within 0.5 s (+ one period) on device time
        assert host.request(FrameType.ARM).accepted
        host.until(lambda: host.last().throttle > 0.3, 5.0, "throttle up again", each=cmd)
        _, t_last_cmd = host.send(FrameType.SETPOINT, p.Setpoint(0.5, 0.003))
        tripped = host.until(lambda: next(
            (f for f in host.telemetry if f.t_ns * 1e-9 > t_last_cmd
             and _state(f.payload.status) == DeviceState.DISARMED), None), 5.0, "watchdog")
        assert tripped.payload.throttle == SAFE_THROTTLE
        assert tripped.payload.status & Status.CMD_STALE
        assert tripped.t_ns * 1e-9 - t_last_cmd <= WATCHDOG + PERIOD + 0.05
        assert tripped.t_ns * 1e-9 - t_last_cmd >= WATCHDOG - 0.01
        # re-arming is needed: commands alone do nothing now
        n1 = len(host.telemetry)
        host.until(lambda: len(host.telemetry) >= n1 + 6, 5.0, "telemetry", each=cmd)
        assert all(f.payload.throttle == SAFE_THROTTLE for f in host.telemetry[n1 + 1:])
        host.until(lambda: host.diag and host.diag[-1].payload.counters["watchdog_trips"],
                   5.0, "DIAG with the watchdog trip")
        c = host.diag[-1].payload.counters
        assert c["estops"] == 1 and c["arms"] == 2 and c["arms_refused"] == 1
        assert c["commands_ignored"] > 0 and c["crc_errors"] == 0
    finally:
        rc = stop_process(proc)
        host.close()
    assert rc == 0, output(proc)
    assert "stopped" in output(proc)[1]


@pytest.mark.realtime
@pytest.mark.timeout(60)
@pytest.mark.integration
def test_device_fuzz_never_yields_a_command(sup_config: Path, link_key: Path):
    """Corrupt, truncated, garbage, wrong-version, forged (another key), replayed and
    tampered (CRC fixed) set-point frames at full throttle while ARMED: the actuators never
    leave the safe set-point, each class is counted, and the device keeps serving."""
    host = UdpHost(0, link_key)
    proc, port = start_device(None, host.port, sup_config, link_key)
    host.device = ("127.0.0.1", port)
    rng = random.Random(606)
    try:
        host.connect()
        host.last()
        assert host.request(FrameType.ARM).accepted
        n0 = len(host.telemetry)
        kinds = {"flip": 0, "trunc": 0, "garbage": 0, "version": 0, "crc": 0, "forged": 0,
                 "replay": 0, "tamper": 0}
        # a valid set-point of the session, captured before (the ARM used it up: a replay)
        captured = p.encode_frame(FrameType.SETPOINT, 0, time.monotonic_ns(),
                                  p.Setpoint(0.9, 0.0055), session=host.link.session.sid,
                                  key=host.link.session.tx_key)
        t_end = time.monotonic() + 0.4  # inside the watchdog window: armed all along
        while time.monotonic() < t_end:
            for _ in range(50):
                good = host.valid_frame(FrameType.SETPOINT, p.Setpoint(0.9, 0.0055))
                kind = rng.choice(list(kinds))
                kinds[kind] += 1
                if kind == "flip":
                    bad = bytearray(good)
                    for bit in rng.sample(range(8 * len(bad)), rng.randint(1, 4)):
                        bad[bit // 8] ^= 1 << (bit % 8)
                    data = bytes(bad)
                elif kind == "trunc":
                    data = good[:rng.randrange(1, len(good))]
                elif kind == "garbage":
                    data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
                elif kind == "version":
                    data = p.encode_frame(FrameType.SETPOINT, 0, 0, p.Setpoint(0.9, 0.0055),
                                          version=1)
                elif kind == "forged":
                    s = host.link.session
                    data = p.encode_frame(FrameType.SETPOINT, s.tx_seq + 5, time.monotonic_ns(),
                                          p.Setpoint(0.9, 0.0055), session=s.sid,
                                          key=bytes(32))
                elif kind == "replay":
                    data = captured
                elif kind == "tamper":
                    bad = bytearray(good)
                    bad[p.HEADER_SIZE + rng.randrange(16)] ^= 1 << rng.randrange(8)
                    bad[-4:] = zlib.crc32(bytes(bad[:-4])).to_bytes(4, "little")
                    data = bytes(bad)
                else:
                    data = good[:-1] + bytes([good[-1] ^ 0xFF])
                host.send_raw(data)
            host.pump(0.005)
        host.until(lambda: len(host.telemetry) >= n0 + 14, 5.0, "telemetry during fuzz")
        # first frame after the fuzz window closes; every frame so far must be at idle
        during = [f.payload for f in host.telemetry[n0:]]
        assert all(t.throttle == SAFE_THROTTLE for t in during)
        assert all(k > 20 for k in kinds.values()), kinds
        host.until(lambda: host.diag and host.diag[-1].t_ns * 1e-9 > t_end, 5.0, "DIAG")
        c = host.diag[-1].payload.counters
        # only HELLO, CONFIRM and the ARM were valid; every forged and tampered frame is a
        # bad tag, every replay a replay (exactly: loopback loses nothing here)
        assert c["commands_accepted"] == 0 and c["rx_frames"] == 3
        assert c["crc_errors"] >= kinds["crc"] and c["bad_version"] >= kinds["version"]
        assert c["truncated"] > 0 and c["garbage_bytes"] > 0
        assert c["bad_tag"] == kinds["forged"] + kinds["tamper"], (c, kinds)
        assert c["replayed"] == kinds["replay"], (c, kinds)
        # still alive and obeying valid frames
        host.request(FrameType.DISARM)
        assert host.request(FrameType.ARM).accepted
        host.until(lambda: host.last().throttle == 0.3, 5.0, "valid command applied",
                   each=lambda: host.send(FrameType.SETPOINT, p.Setpoint(0.3, 0.002)))
    finally:
        rc = stop_process(proc)
        host.close()
    assert rc == 0, output(proc)


# ============================================================================ with ROS
class Probe:
    """A ROS node in the test process, in its own context (this test's domain)."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64MultiArray

        from dfls_ros.drivers.bench_driver import LATCHED_QOS
        from dfls_ros.interface import load_interface

        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("bench_test_probe", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.actuators: list[tuple[float, object]] = []  # (monotonic rx time, msg)
        self.shaft: list[object] = []
        self.diags: list[tuple[float, object]] = []
        self.cmd: tuple[float, float] | None = None
        self._clients: dict[str, object] = {}
        n = self.node
        bi = load_interface()
        n.create_subscription(JointState, "/dfls/engine/actuators",
                              lambda m: self.actuators.append((time.monotonic(), m)),
                              bi.qos("/dfls/engine/actuators"))
        n.create_subscription(JointState, "/dfls/engine/shaft", self.shaft.append,
                              bi.qos("/dfls/engine/shaft"))
        n.create_subscription(DiagnosticArray, "/diagnostics",
                              lambda m: self.diags.append((time.monotonic(), m)), 10)
        self.cmd_pub = n.create_publisher(Float64MultiArray, "/dfls/cmd/actuators",
                                          bi.qos("/dfls/cmd/actuators"))
        self.estop_pub = n.create_publisher(Bool, "/dfls/estop", LATCHED_QOS)
        self._Float64MultiArray = Float64MultiArray
        self._Bool = Bool
        n.create_timer(0.1, self._publish_cmd)  # the controller's 10 Hz

    def _publish_cmd(self) -> None:
        if self.cmd is not None:
            self.cmd_pub.publish(self._Float64MultiArray(data=list(self.cmd)))

    def estop(self) -> None:
        self.estop_pub.publish(self._Bool(data=True))

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)

    def until(self, pred: Callable[[], object], timeout: float, msg: str | Callable[[], str]):
        deadline = time.monotonic() + timeout
        while True:
            v = pred()
            if v:
                return v
            if time.monotonic() >= deadline:
                raise TimeoutError(f"timed out after {timeout} s: "
                                   f"{msg() if callable(msg) else msg}")
            self.ex.spin_once(timeout_sec=0.02)

    def throttle(self) -> float | None:
        return self.actuators[-1][1].position[0] if self.actuators else None

    def call(self, srv_type, name: str, request=None, timeout: float = 15.0,
             attempts: int = 1):
        """Call a service (clients are kept: a fresh client per call invites the DDS race in
        which the first response is lost); ``attempts`` > 1 only for idempotent requests."""
        cli = self._clients.get(name)
        if cli is None:
            cli = self._clients[name] = self.node.create_client(srv_type, name)
        self.until(lambda: cli.service_is_ready(), timeout, f"service {name}")
        for k in range(attempts):
            fut = cli.call_async(request if request is not None else srv_type.Request())
            try:
                self.until(fut.done, timeout / attempts, f"response of {name}")
                return fut.result()
            except TimeoutError:
                cli.remove_pending_request(fut)
                if k == attempts - 1:
                    raise
        raise AssertionError("unreachable")

    def trigger(self, what: str):
        from std_srvs.srv import Trigger

        return self.call(Trigger, f"/bench_driver/{what}", attempts=3)

    def diag_value(self, key: str, since: float = 0.0) -> str | None:
        for t, arr in reversed(self.diags):
            if t < since:
                break
            for st in arr.status:
                if st.name.endswith(": link"):
                    for kv in st.values:
                        if kv.key == key:
                            return kv.value
        return None

    def link_status(self, since: float = 0.0):
        for t, arr in reversed(self.diags):
            if t < since:
                break
            for st in arr.status:
                if st.name.endswith(": link"):
                    return st
        return None


@pytest.fixture
def probe(ros_domain: int):
    pr = Probe()
    yield pr
    pr.close()


def start_driver(env: dict[str, str], device_port: int, local_port: int, key: Path,
                 *params: str):
    args = [PY, "-m", "dfls_ros.drivers.bench_driver", "--ros-args", "--params-file",
            str(ROOT / "config" / "bench_driver.yaml"), "-p", f"device_port:={device_port}",
            "-p", f"local_port:={local_port}", "-p", "diagnostics_period:=0.2",
            "-p", f"key_file:={key}"]
    for prm in params:
        args += ["-p", prm]
    return start_process(args, env=env, cwd=ROOT)


def test_driver_bad_parameters_exit_2(ros_env: dict[str, str], tmp_path: Path):
    bad = tmp_path / "bad_driver.yaml"
    open_key = write_key_file(tmp_path / "open.key")
    open_key.chmod(0o640)
    bad.write_text("bench_driver:\n  ros__parameters:\n    device_port: 99999\n"
                   "    telemetry_timeout: -1.0\n    insecure_loopback: true\n"
                   f"    device_host: 10.1.2.3\n    key_file: {open_key}\n")
    typo = tmp_path / "typo_driver.yaml"
    typo.write_text("bench_driver:\n  ros__parameters:\n    telemetry_timout: 0.5\n")
    wrong_type = tmp_path / "type_driver.yaml"
    wrong_type.write_text("bench_driver:\n  ros__parameters:\n    device_port: '47810'\n")
    expect = {bad: ["device_port must be 1..65535", "telemetry_timeout must be in (0, 60]",
                    "insecure_loopback needs loopback", "accessible by group/others",
                    "chmod 600"],
              typo: ["unknown parameter(s)", "telemetry_timout"],
              wrong_type: ["parameter 'device_port' must be an integer"]}
    for f, texts in expect.items():
        proc = start_process([PY, "-m", "dfls_ros.drivers.bench_driver", "--ros-args",
                              "--params-file", str(f)], env=ros_env, cwd=ROOT)
        try:
            proc.wait(timeout=30)
        finally:
            stop_process(proc)
        assert proc.returncode == 2, output(proc)
        for text in texts:
            assert text in output(proc)[1], output(proc)


@pytest.mark.realtime
@pytest.mark.timeout(90)
def test_driver_lifecycle_transitions(ros_env, probe, sup_config, link_key):
    from lifecycle_msgs.msg import State, Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    local = free_udp_port()
    dev, dport = start_device(ros_env, local, sup_config, link_key)
    drv = start_driver(ros_env, dport, local, link_key, "autostart:=false")
    try:
        def get_state() -> int:
            # idempotent: retried (a lost first response of a fresh service, the DDS race)
            return probe.call(GetState, "/bench_driver/get_state", timeout=30.0,
                              attempts=3).current_state.id

        def change(tid: int) -> bool:
            req = ChangeState.Request()
            req.transition = Transition(id=tid)
            return probe.call(ChangeState, "/bench_driver/change_state", req).success

        assert get_state() == State.PRIMARY_STATE_UNCONFIGURED
        assert change(Transition.TRANSITION_CONFIGURE)
        assert get_state() == State.PRIMARY_STATE_INACTIVE
        # inactive: diagnostics flow, telemetry topics do not, arming is refused
        probe.until(lambda: probe.diag_value("telemetry_frames") not in (None, "0"), 20.0,
                    "driver receives telemetry while inactive")
        assert probe.actuators == []
        r = probe.trigger("arm")
        assert not r.success and "not active" in r.message
        assert change(Transition.TRANSITION_ACTIVATE)
        assert get_state() == State.PRIMARY_STATE_ACTIVE
        probe.until(lambda: len(probe.actuators) >= 5, 20.0, "contract topics while active")
        probe.until(lambda: probe.shaft, 5.0, "shaft topic")
        assert probe.shaft[-1].header.frame_id == "crankshaft"
        assert probe.actuators[-1][1].header.frame_id == "ecu"
        assert probe.throttle() == pytest.approx(SAFE_THROTTLE)
        # arm and move, then deactivate: the driver disarms the bench
        assert probe.trigger("arm").success
        probe.cmd = (0.4, 0.003)
        probe.until(lambda: (probe.throttle() or 0) > 0.2, 10.0, "throttle moves")
        assert change(Transition.TRANSITION_DEACTIVATE)
        assert get_state() == State.PRIMARY_STATE_INACTIVE
        t_deact = time.monotonic()
        probe.until(lambda: probe.diag_value("device_state", since=t_deact) == "DISARMED",
                    10.0, "device disarmed after deactivate")
        n = len(probe.actuators)
        probe.until(lambda: probe.diag_value("commands_while_inactive", since=t_deact)
                    not in (None, "0"), 10.0, "commands no longer forwarded")
        assert len(probe.actuators) - n <= 5  # in-flight messages only: publishing stopped
        probe.cmd = None
        assert change(Transition.TRANSITION_CLEANUP)
        assert get_state() == State.PRIMARY_STATE_UNCONFIGURED
        # cleanup released the UDP port
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            wait_for(lambda: _can_bind(s, local), 5.0, message="UDP port released")
        assert change(Transition.TRANSITION_CONFIGURE)  # and it can be configured again
        assert change(Transition.TRANSITION_ACTIVATE)
        probe.until(lambda: len(probe.actuators) > n + 5, 20.0, "telemetry again")
    finally:
        rc_drv = stop_process(drv)
        rc_dev = stop_process(dev)
    assert rc_drv == 0, output(drv)
    assert rc_dev == 0, output(dev)


def _can_bind(s: socket.socket, port: int) -> bool:
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False


@pytest.mark.realtime
@pytest.mark.timeout(90)
def test_driver_arming_gate_and_estop_latch(ros_env, probe, sup_config, link_key):
    local = free_udp_port()
    dev, dport = start_device(ros_env, local, sup_config, link_key)
    drv = start_driver(ros_env, dport, local, link_key)
    try:
        probe.until(lambda: len(probe.actuators) >= 3, 30.0,
                    lambda: f"telemetry on the contract topics: {output(drv)}")
        # commands are ignored until armed
        probe.cmd = (0.5, 0.003)
        t0 = time.monotonic()
        probe.until(lambda: time.monotonic() - t0 > 1.0 and
                    probe.diag_value("commands_forwarded") not in (None, "0"), 10.0,
                    "commands forwarded")
        assert all(m.position[0] == SAFE_THROTTLE for _, m in probe.actuators)
        r = probe.trigger("arm")
        assert r.success, r.message
        probe.until(lambda: probe.throttle() == pytest.approx(0.5), 10.0, "throttle to 0.5")
        # latched e-stop from the topic: safe at once, arming refused until cleared
        probe.estop()
        t_e = time.monotonic()
        probe.until(lambda: probe.actuators[-1][0] > t_e and
                    probe.throttle() == SAFE_THROTTLE, 5.0, "safe after e-stop")
        probe.until(lambda: probe.diag_value("device_state", since=time.monotonic() - 0.1)
                    == "ESTOP", 5.0, "device reports ESTOP")
        r = probe.trigger("arm")
        assert not r.success and "LATCHED" in r.message, r.message
        r = probe.trigger("disarm")
        assert r.success and "ESTOP" in r.message  # disarm does not clear the latch
        t1 = time.monotonic()
        probe.until(lambda: time.monotonic() - t1 > 0.5, 5.0, "commands keep coming")
        assert all(m.position[0] == SAFE_THROTTLE for t, m in probe.actuators if t > t_e + 0.2)
        r = probe.trigger("clear_estop")
        assert r.success and "DISARMED" in r.message, r.message
        r = probe.trigger("arm")
        assert r.success, r.message
        probe.until(lambda: probe.throttle() == pytest.approx(0.5), 10.0, "moving again")
        # e-stop service too
        r = probe.trigger("estop")
        assert r.success and "ESTOP" in r.message
        probe.until(lambda: probe.throttle() == SAFE_THROTTLE, 5.0, "safe after ~/estop")
        # malformed / NaN commands are rejected by the driver and counted
        probe.cmd = (float("nan"), 0.003)
        probe.until(lambda: probe.diag_value("commands_rejected") not in (None, "0"), 10.0,
                    "rejected commands counted")
    finally:
        probe.cmd = None
        rc_drv = stop_process(drv)
        rc_dev = stop_process(dev)
    assert rc_drv == 0, output(drv)
    assert rc_dev == 0, output(dev)
    assert "did not acknowledge" not in output(drv)[1]


class Proxy:
    """UDP wire between driver and device that the test can cut, and inject garbage into.

    ``a`` faces the driver (it is the driver's ``device_port``); ``b`` faces the device (the
    device's ``--peer``). While cut, nothing passes, but the device's telemetry is still decoded
    here, so the test sees what the bench does while the driver cannot.
    """

    def __init__(self, driver_port: int) -> None:
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", 0))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.driver = ("127.0.0.1", driver_port)
        self.device: tuple[str, int] | None = None
        self.cut = False
        self.dec = p.StreamDecoder()
        self.telemetry: list[p.Frame] = []
        self.last_setpoint_fwd = 0.0  # monotonic time the last SETPOINT went to the device
        self._peek = p.StreamDecoder()
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop:
            ready, _, _ = select.select([self.a, self.b], [], [], 0.05)
            for s in ready:
                try:
                    data, _ = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.b:  # from the device
                    for f in self.dec.feed_datagram(data):
                        if f.type == FrameType.TELEMETRY:
                            self.telemetry.append(f)
                    if not self.cut:
                        self.a.sendto(data, self.driver)
                elif not self.cut and self.device is not None:
                    if any(f.type == FrameType.SETPOINT for f in self._peek.feed_datagram(data)):
                        self.last_setpoint_fwd = time.monotonic()
                    self.b.sendto(data, self.device)

    def inject_to_driver(self, data: bytes) -> None:
        self.a.sendto(data, self.driver)

    def close(self) -> None:
        self._stop = True
        self._t.join(timeout=2.0)
        self.a.close()
        self.b.close()


@pytest.mark.realtime
@pytest.mark.timeout(90)
def test_link_loss_puts_device_in_safe_state_within_watchdog(ros_env, probe, sup_config,
                                                            link_key):
    local = free_udp_port()
    proxy = Proxy(local)
    dev, dport = start_device(ros_env, proxy.b.getsockname()[1], sup_config, link_key)
    proxy.device = ("127.0.0.1", dport)
    # use_sim_time with nobody publishing /clock: ROS time stands still at 0, so the driver's
    # telemetry watchdog and diagnostics only work because they run on the steady clock
    drv = start_driver(ros_env, proxy.a.getsockname()[1], local, link_key,
                       "use_sim_time:=true")
    try:
        probe.until(lambda: len(probe.actuators) >= 3, 30.0,
                    lambda: f"telemetry through the proxy: {output(drv)}")
        assert probe.actuators[-1][1].header.stamp.sec == 0  # sim time, no /clock
        # garbage on the driver's side of the wire: counted, nothing else happens
        rng = random.Random(5)
        good = p.encode_frame(FrameType.TELEMETRY, 1, 1, p.Telemetry(*([0.0] * 7), 0))
        for _ in range(200):  # (UDP may drop some of this burst; the counts are lower bounds)
            if rng.random() < 0.25:
                proxy.inject_to_driver(good[:-1] + b"\x00")  # bad CRC
            else:
                proxy.inject_to_driver(bytes(rng.randrange(256)
                                             for _ in range(rng.randrange(90))))
        probe.until(lambda: int(probe.diag_value("crc_errors") or 0) >= 5, 10.0,
                    lambda: f"driver counts CRC errors: {probe.link_status()}")
        assert int(probe.diag_value("garbage_bytes") or 0) > 0
        assert probe.link_status().level == DIAG_OK  # still OK: telemetry keeps flowing

        assert probe.trigger("arm").success
        probe.cmd = (0.45, 0.003)
        probe.until(lambda: probe.throttle() == pytest.approx(0.45), 10.0, "throttle up")
        # cut the wire (timeouts counted from here: one may come at start-up, when the
        # watchdog runs before the device's first frame: the count was 2 in one CI run)
        timeouts_before = int(probe.diag_value("telemetry_timeouts") or 0)
        proxy.cut = True
        t_cut = time.monotonic()
        last_fwd = proxy.last_setpoint_fwd
        safe = wait_for(lambda: next((f for f in proxy.telemetry if f.t_ns * 1e-9 > t_cut and
                                      f.payload.throttle == SAFE_THROTTLE), None), 5.0,
                        message="device safe after link loss")
        assert safe.payload.status & Status.SAFE_OUTPUT
        assert _state(safe.payload.status) == DeviceState.DISARMED
        # on the device's own clock: safe within the watchdog time of the last set-point
        assert safe.t_ns * 1e-9 - last_fwd <= WATCHDOG + PERIOD + 0.05
        # the driver sees the telemetry loss (steady-clock watchdog) -> diagnostics ERROR
        probe.until(lambda: (st := probe.link_status(since=t_cut)) is not None
                    and st.level == DIAG_ERROR and st.message == "telemetry lost", 10.0,
                    "driver reports telemetry lost")
        n_lost = len(probe.actuators)
        # restore: telemetry resumes, but the bench stays disarmed; commands do nothing
        proxy.cut = False
        t_back = time.monotonic()
        probe.until(lambda: len(probe.actuators) > n_lost + 10, 10.0, "telemetry resumes")
        assert all(m.position[0] == SAFE_THROTTLE for t, m in probe.actuators if t > t_back)
        assert probe.diag_value("device_state", since=t_back) == "DISARMED"
        assert int(probe.diag_value("telemetry_timeouts", since=t_back)) == timeouts_before + 1
        assert int(probe.diag_value("frames_lost", since=t_back)) > 0
        # only re-arming resumes, once the driver's loss window has the outage behind it
        # (link_quality.py: a blackout inside the window is loss)
        probe.until(lambda: (st := probe.link_status(since=time.monotonic() - 0.3)) is not None
                    and st.level == DIAG_OK, 15.0, lambda: f"link OK: {probe.link_status()}")
        assert probe.trigger("arm").success
        probe.until(lambda: probe.throttle() == pytest.approx(0.45), 10.0, "resumes on arm")
    finally:
        probe.cmd = None
        rc_drv = stop_process(drv)
        rc_dev = stop_process(dev)
        proxy.close()
    assert rc_drv == 0, output(drv)
    assert rc_dev == 0, output(dev)



# ============================================================================ in-process
class _FakeOut:
    def __init__(self, tps: float, fuel: float) -> None:
        self.engine_speed, self.engine_torque, self.lambda_ = 300.0, 20.0, 0.9
        self.thrust, self.manifold_pressure = 300.0, 90000.0
        self.throttle, self.fuel_flow = tps, fuel


class _FakePlant:
    def __init__(self) -> None:
        self.fail = False
        self.inputs: list[tuple[float, float]] = []

    def reset(self, u):
        return _FakeOut(*u)

    def step(self, u, dt):
        if self.fail:
            raise ValueError("boom")
        self.inputs.append(tuple(u))
        return _FakeOut(*u)


def _device(**kw):
    from dfls_ros.drivers.bench_device import BenchDevice
    from dfls_ros.drivers.supervisor import SafetySupervisor

    sent: list[tuple[bytes, tuple[str, int]]] = []
    plant = _FakePlant()
    dev = BenchDevice(plant, SafetySupervisor(now=0.0), lambda d, a: sent.append((d, a)),
                      ("127.0.0.1", 9), 20.0, now=0.0, **kw)
    return dev, plant, sent


def _frames(sent, addr=None):
    dec = p.StreamDecoder()
    return [f for d, a in sent if addr is None or a == addr for f in dec.feed_datagram(d)]


class _Enc:
    """The host end of a session opened with ``dev`` (in-process handshake)."""

    def __init__(self, dev, addr=("127.0.0.1", 5555)) -> None:
        from dfls_ros.drivers.link import DeviceEndpoint

        ring = KeyRing({1: bytes(range(32))}, 1)
        dev.link = DeviceEndpoint(ring)
        self.host = HostEndpoint(ring)
        dev.handle_datagram(self.host.hello(), addr, 0.0)
        (ch,) = [f for f in self.host.decoder.feed_datagram(dev._last_tx)]
        dev.handle_datagram(self.host.accept_challenge(ch.payload), addr, 0.0)

    def encode(self, ftype, payload=None):
        return self.host.encode(ftype, payload)


def test_bench_device_logic_units_acks_and_foreign_senders():
    dev, plant, sent = _device(accept_from="127.0.0.1")
    dev._send = lambda d, a: (sent.append((d, a)), setattr(dev, "_last_tx", d))
    enc = _Enc(dev)
    sent.clear()
    dev.handle_datagram(enc.encode(FrameType.ARM)[1], ("127.0.0.1", 5555), 0.01)
    (ack,) = [f for f in _frames(sent, ("127.0.0.1", 5555)) if f.type == FrameType.ACK]
    assert ack.payload.accepted and ack.payload.acked_seq == 1  # seq 0: the CONFIRM
    # a set-point from another host is ignored and counted
    dev.handle_datagram(enc.encode(FrameType.SETPOINT, p.Setpoint(0.5, 0.003))[1],
                        ("10.0.0.9", 5555), 0.02)
    assert dev.counters["foreign_datagrams"] == 1 and dev.sup.counters["commands_accepted"] == 0
    dev.handle_datagram(enc.encode(FrameType.SETPOINT, p.Setpoint(0.5, 0.003))[1],
                        ("127.0.0.1", 5555), 0.03)
    for k in range(1, 30):
        tel = dev.tick(0.03 + 0.05 * k)
        dev.handle_datagram(enc.encode(FrameType.SETPOINT, p.Setpoint(0.5, 0.003))[1],
                            ("127.0.0.1", 5555), 0.03 + 0.05 * k)
    # the plant gets TPS in %, the wire carries the fraction
    assert plant.inputs[-1] == pytest.approx((50.0, 0.003))
    assert tel.throttle == pytest.approx(0.5) and tel.status & Status.ARMED
    tels = [f for f in _frames(sent, ("127.0.0.1", 9)) if f.type == FrameType.TELEMETRY]
    assert len(tels) == 29
    assert any(f.type == FrameType.DIAG for f in _frames(sent, ("127.0.0.1", 9)))


def test_bench_device_sensor_noise_is_seeded():
    tels = []
    for seed in (1, 1, 2):
        dev, _, _ = _device(noise={"thrust": 5.0, "lambda_": 0.01}, seed=seed)
        tels.append([dev.tick(0.05 * k) for k in range(1, 20)])
    assert tels[0] == tels[1] and tels[0] != tels[2]
    thr = [t.thrust for t in tels[0]]
    assert max(thr) != min(thr) and abs(sum(thr) / len(thr) - 300.0) < 5.0
    assert all(t.engine_speed == 300.0 for t in tels[0])  # no noise asked on speed
    with pytest.raises(ValueError, match="noise channel"):
        _device(noise={"rpm": 1.0})


def test_bench_device_plant_error_estops_and_overrun_is_flagged():
    dev, plant, sent = _device()
    dev.sup.request_arm(0.0)
    dev.note_overrun(3)
    tel = dev.tick(0.05)
    assert tel.status & Status.OVERRUN and dev.counters["overruns"] == 3
    assert not dev.tick(0.1).status & Status.OVERRUN
    plant.fail = True
    tel = dev.tick(0.15)
    assert dev.sup.state == DeviceState.ESTOP and dev.counters["plant_errors"] == 1
    assert tel.status & Status.ESTOP


def test_driver_messages_follow_the_contract():
    from std_msgs.msg import Float64MultiArray

    from dfls_ros.drivers.bench_driver import _ContractMessages
    from dfls_ros.interface import load_interface

    bi = load_interface()
    cm = _ContractMessages(bi)
    assert sorted(cm.topics) == sorted(t.name for t in bi.by_direction("bench_to_controller"))
    tel = p.Telemetry(612.5, 41.25, 0.82, 784.5, 65000.0, 0.355, 0.0031, 0)
    msgs = cm.build(tel, 1_500_000_000)
    got = {}
    for topic, msg in msgs.items():
        assert isinstance(msg, bi.msg_type(topic))
        got.update(bi.decode_checked(topic, msg).signals)
    assert got == {"engine_speed": 612.5, "engine_torque": 41.25, "lambda": 0.82,
                   "thrust": 784.5, "manifold_pressure": 65000.0, "throttle_actual": 0.355,
                   "fuel_flow_actual": 0.0031}
    assert msgs["/dfls/fan/thrust"].header.stamp.sec == 1
    assert cm.command(Float64MultiArray(data=[0.3, 0.002])) == (0.3, 0.002)
    for bad in ([], [0.3], [float("nan"), 0.002], [0.3, float("inf")]):
        assert cm.command(Float64MultiArray(data=bad)) is None


@pytest.mark.realtime
def test_sixty_percent_loss_degrades_the_link_disarms_and_rearming_is_needed(
        ros_env, probe, sup_config, link_key):
    """Issue 15: at 60 % loss each way some set-points still get through (two copies per
    command), so the device's watchdog alone may never fire. The driver's loss window
    (link_quality.py) declares the link degraded and disarms the bench; arming is refused while
    degraded; after the link is good again the driver says so and the bench stays disarmed
    until ``~/arm``."""
    from fault_proxy import FaultProxy, Faults

    local = free_udp_port()
    proxy = FaultProxy(("127.0.0.1", 9), ("127.0.0.1", local), seed=7)
    dev = drv = None
    try:
        dev, dport = start_device(ros_env, proxy.port_b, sup_config, link_key)
        proxy.device = ("127.0.0.1", dport)
        drv = start_driver(ros_env, proxy.port_a, local, link_key)
        probe.until(lambda: len(probe.actuators) >= 3, 30.0,
                    lambda: f"telemetry through the proxy: {output(drv)}")
        assert probe.trigger("arm").success
        probe.cmd = (0.3, 0.002)
        probe.until(lambda: probe.throttle() == pytest.approx(0.3), 10.0, "throttle up")
        for d in ("h2d", "d2h"):
            proxy.set_faults(d, Faults(loss=0.6))
        t_bad = time.monotonic()

        def degraded() -> bool:
            st = probe.link_status(since=t_bad)
            return st is not None and st.message.startswith("link degraded")
        probe.until(degraded, 20.0, lambda: f"driver: link degraded ({probe.link_status()})")
        assert float(probe.diag_value("frame_loss_window_pct", since=t_bad)) > 40.0
        refused = probe.trigger("arm")  # decided by the driver, not sent over the link
        assert not refused.success and "link degraded" in refused.message, refused.message
        # set-points are held back while degraded (the device's watchdog idles it anyway)
        probe.until(lambda: int(probe.diag_value("commands_while_degraded") or 0) > 0, 5.0,
                    "commands held back while degraded")
        # the bench goes to idle (the driver's DISARM, or its own watchdog) and reports it
        probe.until(lambda: probe.diag_value("device_state", since=t_bad) == "DISARMED"
                    and probe.throttle() == pytest.approx(SAFE_THROTTLE), 20.0,
                    lambda: f"device disarmed at 60 % loss: {probe.link_status()}")
        for d in ("h2d", "d2h"):
            proxy.set_faults(d, Faults())
        t_good = time.monotonic()
        probe.until(lambda: (st := probe.link_status(since=t_good)) is not None
                    and st.level == DIAG_OK, 20.0,
                    lambda: f"driver: link restored ({probe.link_status()})")
        assert probe.diag_value("device_state", since=t_good) == "DISARMED"  # not by itself
        assert int(probe.diag_value("link_degradations")) == 1
        assert probe.trigger("arm").success
        probe.until(lambda: probe.throttle() == pytest.approx(0.3), 10.0, "re-armed: follows")
    finally:
        for proc in (drv, dev):
            if proc is not None:
                stop_process(proc)
        proxy.close()
