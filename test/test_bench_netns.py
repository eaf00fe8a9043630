"""Two hosts on one machine: controller and bench in two network namespaces, DDS over a veth.

The test makes two namespaces joined by one veth pair (the only addresses they have, plus their
own loopback), runs bench_device + bench_driver + a monitor in the bench namespace and the real
controller side in the controller namespace (ampc_controller, reference_profile with a hover
profile, and an operator console, test/bench_netns_agent.py, that calls the arming service and
watches the controller's /diagnostics), then cuts the veth:

* the graph works across the namespaces (telemetry one way, commands and services the other):
  the controller tracks and, once armed, the bench follows its commands off idle;
* cutting the link puts the bench in its safe state within its watchdog time and the
  controller in ERROR (stale inputs, safe command);
* restoring it brings the controller back to tracking and the commands across, but the bench
  moves only after re-arming.

Skipped, with the reason, where network namespaces cannot be created (not root, no CAP_NET_ADMIN,
no ``ip``). DDS: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (multicast discovery on the veth) and
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, so that Fast DDS's shared-memory transport, which ignores
network namespaces, cannot carry the traffic past the cut.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from proc_utils import output, start_process, stop_process, wait_for

from dfls_ros.drivers.link_auth import write_key_file

ROOT = Path(__file__).resolve().parents[1]
AGENT = Path(__file__).resolve().parent / "bench_netns_agent.py"
PY = sys.executable
SAFE_THROTTLE = 0.05
WATCHDOG = 0.5  # s, device command timeout
BENCH_IP, CTRL_IP = "10.237.0.1", "10.237.0.2"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20,
                          check=check)


class Netns:
    """Two namespaces and a veth pair between them; removed by :meth:`close`."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.bench, self.ctrl = f"dflsb{tag}", f"dflsc{tag}"
        self.vb, self.vc = f"dvb{tag}", f"dvc{tag}"
        self.made: list[str] = []
        for ns in (self.bench, self.ctrl):
            _ip("netns", "add", ns)
            self.made.append(ns)
        _ip("link", "add", self.vb, "type", "veth", "peer", "name", self.vc)
        _ip("link", "set", self.vb, "netns", self.bench)
        _ip("link", "set", self.vc, "netns", self.ctrl)
        for ns, dev, addr in ((self.bench, self.vb, BENCH_IP), (self.ctrl, self.vc, CTRL_IP)):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
            self._routes(ns, dev)

    @staticmethod
    def _routes(ns: str, dev: str) -> None:
        # multicast (DDS discovery) has no route in a bare namespace
        _ip("-n", ns, "route", "replace", "224.0.0.0/4", "dev", dev)

    def cut(self) -> None:
        _ip("-n", self.ctrl, "link", "set", self.vc, "down")

    def restore(self) -> None:
        _ip("-n", self.ctrl, "link", "set", self.vc, "up")
        self._routes(self.ctrl, self.vc)
        self._routes(self.bench, self.vb)  # routes over a downed link may have been flushed

    def exec(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def close(self) -> None:
        for ns in self.made:
            _ip("netns", "del", ns, check=False)


@pytest.fixture
def netns():
    if shutil.which("ip") is None:
        pytest.skip("network namespaces: the 'ip' tool (iproute2) is not installed")
    probe = f"dflsprobe{os.getpid() % 100000}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        pytest.skip(f"network namespaces not available here: 'ip netns add' failed: "
                    f"{r.stderr.strip() or r.stdout.strip()} (needs root / CAP_NET_ADMIN)")
    _ip("netns", "del", probe, check=False)
    ns = Netns()
    try:
        yield ns
    finally:
        ns.close()


class Lines:
    """Parsed stdout lines of an agent."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.proc = proc

    def events(self, kind: str) -> list[list[str]]:
        out, _ = output(self.proc)
        return [ln.split(" ", 4)[1:] for ln in out.splitlines() if ln.startswith(kind + " ")]

    def tel(self) -> list[tuple[float, float]]:
        return [(float(t), float(v)) for t, v in self.events("tel")]


def _call(proc: subprocess.Popen[bytes], name: str) -> None:
    assert proc.stdin is not None
    proc.stdin.write(f"call {name}\n".encode())
    proc.stdin.flush()


HOVER = """name: netns_hover
description: hover 60 kgf at lambda 1.0 for as long as the test runs
duration_s: 600.0
thrust_kgf:
  - [0.0, 60.0]
lambda:
  - [0.0, 1.0]
"""


@pytest.mark.realtime
@pytest.mark.timeout(150)
@pytest.mark.integration
def test_two_namespaces_over_dds_link_cut_and_restore(netns: Netns, ros_env, tmp_path):
    env = dict(ros_env)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    env["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
    env.pop("ROS_STATIC_PEERS", None)
    sup = tmp_path / "supervisor.yaml"
    sup.write_text("supervisor:\n  lambda_min: 0.01\n  lambda_max: 100.0\n")
    profile = tmp_path / "netns_hover.yaml"
    profile.write_text(HOVER)
    key = write_key_file(tmp_path / "link.key")  # the authenticated bench link
    bench, ctrl_ns = netns.exec(netns.bench), netns.exec(netns.ctrl)
    procs: list[subprocess.Popen[bytes]] = []
    try:
        dev = start_process([*bench, PY, "-m", "dfls_ros.drivers.bench_device", "--port",
                             "47810", "--peer", "127.0.0.1:47811", "--supervisor-config",
                             str(sup), "--key-file", str(key)], env=env, cwd=ROOT)
        procs.append(dev)
        drv = start_process([*bench, PY, "-m", "dfls_ros.drivers.bench_driver", "--ros-args",
                             "--params-file", str(ROOT / "config" / "bench_driver.yaml"),
                             "-p", "diagnostics_period:=0.2", "-p", f"key_file:={key}"],
                            env=env, cwd=ROOT)
        procs.append(drv)
        mon_p = start_process([*bench, PY, str(AGENT), "--mode", "monitor"], env=env, cwd=ROOT)
        procs.append(mon_p)
        procs.append(start_process([*ctrl_ns, PY, "-m", "dfls_ros.nodes.reference_profile",
                                    "--ros-args", "--params-file",
                                    str(ROOT / "config" / "reference_profile.yaml"),
                                    "-p", f"profile:={profile}"], env=env, cwd=ROOT))
        procs.append(start_process([*ctrl_ns, PY, "-m", "dfls_ros.nodes.ampc_controller",
                                    "--ros-args", "--params-file",
                                    str(ROOT / "config" / "ampc_controller.yaml")],
                                   env=env, cwd=ROOT))
        op_p = start_process([*ctrl_ns, PY, str(AGENT), "--mode", "operator"], env=env,
                             cwd=ROOT, stdin_pipe=True)
        procs.append(op_p)
        mon, op = Lines(mon_p), Lines(op_p)

        def alive() -> str:
            return "; ".join(f"{p.args[4:7]} rc={p.poll()} err={output(p)[1][-400:]!r}"
                             for p in procs)

        def controller(level: str, after: float) -> bool:
            return any(float(t) > after and s == level for t, s, *_ in op.events("state"))

        def off_idle(after: float) -> bool:  # the bench follows the controller's commands
            return any(t > after and v > SAFE_THROTTLE + 0.02 for t, v in mon.tel())

        # the graph works across the namespaces: telemetry reaches the controller, which tracks
        wait_for(lambda: len(op.tel()) >= 5, 40.0,
                 message=lambda: f"telemetry in the controller namespace: {alive()}")
        wait_for(lambda: controller("OK", 0.0), 40.0,
                 message=lambda: f"controller tracking: {op.events('state')} {alive()}")
        assert all(v == SAFE_THROTTLE for _, v in mon.tel())  # disarmed: commands ignored
        # the arming service, called from the controller namespace
        _call(op_p, "arm")
        srv = wait_for(lambda: op.events("srv"), 30.0, message=lambda: f"arm reply: {alive()}")
        assert srv[-1][1] == "arm" and srv[-1][2] == "True", srv
        wait_for(lambda: off_idle(0.0), 15.0,
                 message=lambda: f"bench follows the controller: {mon.tel()[-3:]}")
        t_on = time.monotonic()  # a second of closed-loop control across the link
        wait_for(lambda: len([t for t, v in mon.tel() if t > t_on and v > SAFE_THROTTLE]) >= 20,
                 10.0, message=lambda: f"closed loop across the link: {mon.tel()[-3:]}")
        assert not controller("ERROR", t_on), op.events("state")

        # cut the link
        t_cut = time.monotonic()
        netns.cut()
        safe = wait_for(lambda: next(((t, v) for t, v in mon.tel()
                                      if t > t_cut and v == SAFE_THROTTLE), None), 10.0,
                        message="bench safe after the cut")
        # the last command crossed the veth before t_cut; + DDS delivery and one 50 ms step
        assert safe[0] - t_cut <= WATCHDOG + 0.3, safe[0] - t_cut
        wait_for(lambda: controller("ERROR", t_cut), 10.0,
                 message=lambda: f"controller in ERROR (stale inputs): {op.events('state')}")
        wait_for(lambda: any(float(t) > safe[0] and st == "DISARMED"
                             for t, st, _ in mon.events("diag")), 10.0,
                 message="bench reports DISARMED")

        # restore: the controller tracks and commands again, the bench idles until re-armed
        t_back = time.monotonic()
        netns.restore()
        wait_for(lambda: controller("OK", t_back), 30.0,
                 message=lambda: f"controller tracking again: {op.events('state')} {alive()}")

        def forwarded_after_restore() -> bool:
            d = [(float(t), int(n)) for t, _, n in mon.events("diag") if float(t) > t_back]
            return len(d) >= 2 and d[-1][1] > d[0][1]

        wait_for(forwarded_after_restore, 30.0, message="commands cross the veth again")
        t_check = time.monotonic()
        wait_for(lambda: len([t for t, _ in mon.tel() if t > t_check]) >= 20, 10.0,
                 message="telemetry after restore")
        assert all(v == SAFE_THROTTLE for t, v in mon.tel() if t > t_cut + 1.0)
        n_srv = len(op.events("srv"))
        _call(op_p, "arm")
        wait_for(lambda: len(op.events("srv")) > n_srv, 30.0, message="second arm reply")
        assert op.events("srv")[-1][2] == "True"
        t_arm = time.monotonic()
        wait_for(lambda: off_idle(t_arm), 15.0, message="bench resumes only after re-arming")
    finally:
        codes = [stop_process(p) for p in reversed(procs)]
    assert all(c == 0 for c in codes), [(p.args, c, output(p)[1][-500:])
                                        for p, c in zip(reversed(procs), codes, strict=True)]
