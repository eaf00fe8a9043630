"""Live view: the Foxglove bridge (``python -m dfls_ros.live``) and the shipped layout.

The bridge runs as a child process in this test's ROS domain; a minimal WebSocket client (stdlib
sockets, protocol ``foxglove.sdk.v1``) checks the advertised channels, subscribes, and receives
what a test node publishes on the contract topics: the raw CDR (decodes to the same message) and
the derived bench-unit JSON (kgf, reference in force, relative error, controller solve time).
"""

from __future__ import annotations

import base64
import json
import os
import re
import socket
import struct
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk not installed")

from proc_utils import output, start_process, stop_process, wait_for  # noqa: E402

from dfls_ros.interface import load_interface  # noqa: E402
from dfls_ros.live import (  # noqa: E402
    CONTROLLER_CHANNEL,
    CONTROLLER_FIELDS,
    DEFAULT_PORT,
    build_layout,
    display_fields,
    live_topic,
)
from dfls_ros.units import KGF  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ITF = load_interface()


# ------------------------------------------------------------------------ layout
def _leaves(node):
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_layout_file_is_the_generated_one_and_plots_existing_fields():
    shipped = json.loads((ROOT / "config" / "foxglove_layout.json").read_text())
    assert shipped == build_layout(), "regenerate: python -m dfls_ros.live --write-layout " \
                                      "config/foxglove_layout.json"
    assert sorted(_leaves(shipped["layout"])) == sorted(shipped["configById"])
    fields = {live_topic(n): set(display_fields(ITF, t)) for n, t in ITF.topics.items()}
    fields[CONTROLLER_CHANNEL] = set(CONTROLLER_FIELDS)
    titles = []
    for pid, cfg in shipped["configById"].items():
        if not pid.startswith("Plot!"):
            assert cfg["topicToRender"] == "/diagnostics"
            continue
        titles.append(cfg["foxglovePanelTitle"])
        for p in cfg["paths"]:
            channel, _, field = p["value"].rpartition(".")
            assert field in fields[channel], p["value"]
    for want in ("Thrust vs reference [kgf]", "Lambda vs reference", "Throttle TPS [%]",
                 "Fuel flow [g/s]", "Engine speed [rpm]", "Engine torque [N.m]",
                 "QP solve time [ms]"):
        assert any(t.startswith(want) for t in titles), want


# ------------------------------------------------------------------------ websocket client
class WsClient:
    """Just enough of RFC 6455 for the foxglove.sdk.v1 protocol (client side)."""

    def __init__(self, port: int, timeout: float = 10.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
             f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
             "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
             ).encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("closed during handshake")
            buf += chunk
        head, self.buf = buf.split(b"\r\n\r\n", 1)
        assert head.split(b"\r\n")[0].split()[1] == b"101", head

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self, timeout: float) -> tuple[int, bytes] | None:
        """(opcode, payload) of the next frame, None if nothing within ``timeout`` s."""
        if not self.buf:
            self.sock.settimeout(timeout)
            try:
                self.buf = self.sock.recv(65536)
            except TimeoutError:
                return None
            if not self.buf:
                raise ConnectionError("closed")
        self.sock.settimeout(10.0)
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack(">H", self._read(2))
        elif n == 127:
            (n,) = struct.unpack(">Q", self._read(8))
        mask = self._read(4) if b1 & 0x80 else None
        data = self._read(n)
        if mask:
            data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
        return b0 & 0x0F, data

    def send_json(self, obj: dict) -> None:
        data = json.dumps(obj).encode()
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126
                                else bytes([0x80 | 126]) + struct.pack(">H", n))
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def close(self) -> None:
        self.sock.close()


def _port_of(proc) -> int | None:
    m = re.search(r"ws://[\d.]+:(\d+)", output(proc)[0])
    return int(m.group(1)) if m else None


@pytest.fixture
def bridge(ros_env):
    proc = start_process([sys.executable, "-m", "dfls_ros.live", "--port", "0"], env=ros_env,
                         cwd=ROOT)
    try:
        port = wait_for(lambda: _port_of(proc) or (proc.poll() is not None and -1), 60,
                        message=lambda: "bridge start: " + "\n".join(output(proc)))
        assert port > 0, output(proc)
        yield proc, port
    finally:
        stop_process(proc)


@pytest.mark.timeout(120)
def test_bridge_advertises_and_forwards_contract_topics(bridge, ros_domain):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message

    proc, port = bridge
    ws = WsClient(port)
    channels: dict[str, dict] = {}
    need = {"/dfls/fan/thrust", live_topic("/dfls/fan/thrust"), CONTROLLER_CHANNEL,
            "/diagnostics", live_topic("/dfls/engine/lambda"), live_topic("/dfls/reference")}
    deadline = time.monotonic() + 30
    server_info = None
    while not need <= set(channels) and time.monotonic() < deadline:
        frame = ws.recv(0.5)
        if frame and frame[0] == 1:
            msg = json.loads(frame[1])
            if msg["op"] == "serverInfo":
                server_info = msg
            elif msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
    assert server_info is not None
    assert need <= set(channels), sorted(channels)
    raw = channels["/dfls/fan/thrust"]
    assert raw["encoding"] == "cdr" and raw["schemaEncoding"] == "ros2msg"
    assert raw["schemaName"] == "geometry_msgs/msg/WrenchStamped"
    assert "Wrench wrench" in raw["schema"]
    assert channels[live_topic("/dfls/fan/thrust")]["encoding"] == "json"
    assert set(ITF.topics) <= set(channels)

    subs = {1: "/dfls/fan/thrust", 2: live_topic("/dfls/fan/thrust"), 3: CONTROLLER_CHANNEL,
            4: live_topic("/dfls/engine/lambda")}
    ws.send_json({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]})

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    node = rclpy.create_node("live_test_pub", context=ctx)
    try:
        pubs = {n: node.create_publisher(ITF.msg_type(n), n, ITF.qos(n))
                for n in ("/dfls/fan/thrust", "/dfls/engine/lambda", "/dfls/reference")}
        diag_pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        t0 = 1_000_000_000_000
        offs = [j * 100_000_000 for j in range(1, 11)]
        pubs["/dfls/reference"].publish(ITF.encode_trajectory(
            "/dfls/reference", t0, offs, [[78.0 * KGF, 0.9]] * 10))
        st = DiagnosticStatus(name="ampc_controller", values=[
            KeyValue(key="solve_ms", value="3.5"), KeyValue(key="fallbacks", value="2"),
            KeyValue(key="qp_status", value="solved"), KeyValue(key="mode", value="tracking")])
        got: dict[int, list] = {i: [] for i in subs}
        deadline = time.monotonic() + 60
        k = 0
        def done() -> bool:  # every subscription served, the reference known to the bridge
            return all(got.values()) and all(
                json.loads(got[i][-1])[f] is not None
                for i, f in ((2, "thrust_ref"), (4, "lambda_ref")))

        while not done() and time.monotonic() < deadline:
            stamp = t0 + 150_000_000 + k * 1_000_000
            pubs["/dfls/fan/thrust"].publish(ITF.encode("/dfls/fan/thrust",
                                                        {"thrust": 80.0 * KGF}, stamp_ns=stamp))
            pubs["/dfls/engine/lambda"].publish(ITF.encode("/dfls/engine/lambda",
                                                           {"lambda": 0.918}, stamp_ns=stamp))
            diag_pub.publish(DiagnosticArray(status=[st]))
            k += 1
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                frame = ws.recv(0.05)
                if frame and frame[0] == 2 and frame[1][0] == 0x01:
                    sub_id, _log_time = struct.unpack_from("<IQ", frame[1], 1)
                    if sub_id in got:
                        got[sub_id].append(frame[1][13:])
        assert done(), ({i: len(v) for i, v in got.items()}, output(proc))
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        ws.close()

    wrench = deserialize_message(got[1][-1], WrenchStamped)
    assert wrench.wrench.force.z == pytest.approx(80.0 * KGF)
    assert wrench.header.frame_id == "force_meter"
    thrust = json.loads(got[2][-1])
    assert thrust["thrust_kgf"] == pytest.approx(80.0)
    assert thrust["thrust"] == pytest.approx(80.0 * KGF)
    assert thrust["thrust_ref_kgf"] == pytest.approx(78.0)
    assert thrust["thrust_rel_err_pct"] == pytest.approx(100 * 2 / 78)
    ctl = json.loads(got[3][-1])
    assert ctl["solve_ms"] == 3.5 and ctl["fallbacks"] == 2 and ctl["qp_status"] == "solved"
    lam = json.loads(got[4][-1])
    assert lam["lambda"] == pytest.approx(0.918) and lam["lambda_ref"] == pytest.approx(0.9)
    assert lam["lambda_rel_err_pct"] == pytest.approx(2.0)


def test_port_in_use_is_a_clear_error(ros_env):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = start_process([sys.executable, "-m", "dfls_ros.live", "--port", str(port)],
                             env=ros_env, cwd=ROOT)
        try:
            rc = proc.wait(timeout=60)
        finally:
            stop_process(proc)
    assert rc == 2
    assert f"cannot listen on 127.0.0.1:{port}" in output(proc)[1]


def test_default_port():
    assert DEFAULT_PORT == 8765


@pytest.mark.timeout(120)
def test_all_topics_bridges_a_late_non_contract_topic(ros_env, ros_domain):
    import rclpy
    from std_msgs.msg import String

    proc = start_process([sys.executable, "-m", "dfls_ros.live", "--port", "0", "--all-topics"],
                         env=ros_env, cwd=ROOT)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    node = rclpy.create_node("live_test_chatter", context=ctx)
    ws = None
    try:
        port = wait_for(lambda: _port_of(proc) or (proc.poll() is not None and -1), 60,
                        message=lambda: "bridge start: " + "\n".join(output(proc)))
        assert port > 0, output(proc)
        ws = WsClient(port)
        pub = node.create_publisher(String, "/chatter_live_test", 10)
        seen: dict[str, dict] = {}
        deadline = time.monotonic() + 60
        while "/chatter_live_test" not in seen and time.monotonic() < deadline:
            pub.publish(String(data="hello"))
            frame = ws.recv(0.2)
            if frame and frame[0] == 1:
                msg = json.loads(frame[1])
                if msg["op"] == "advertise":
                    seen.update({c["topic"]: c for c in msg["channels"]})
        assert "/chatter_live_test" in seen, (sorted(seen), output(proc))
        assert seen["/chatter_live_test"]["schemaName"] == "std_msgs/msg/String"
    finally:
        if ws is not None:
            ws.close()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        stop_process(proc)
