"""The graph's overhead cuts (issue 16) keep behaviour: the lean executor serves every kind of
entity, the recorder's CDR ledger parse equals the message parse, and engine_sim's prepared
lockstep samples are the samples it would have computed at the tick (same bytes).

Speed itself is measured in benchmarks/graph_bench.py, never asserted here.
"""

from __future__ import annotations

import time
from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import serialize_message

from dfls_ros.nodes.sim_clock import parse_ledger, parse_ledger_cdr


def _ledger(node: str, sec: int, nsec: int, counts: dict[str, int], extra: bool) -> Any:
    m = DiagnosticArray()
    m.header.frame_id = node
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
    st = DiagnosticStatus(name=node, message="m" * 3, hardware_id="hw")
    st.level = b"\x02"
    st.values = [KeyValue(key=k, value=str(v)) for k, v in counts.items()]
    m.status = [st] + ([DiagnosticStatus(name="x", values=[KeyValue(key="/y", value="7")])]
                       if extra else [])
    return m


@pytest.mark.parametrize("node,sec,nsec,counts,extra", [
    ("engine_sim", 0, 0, {}, False),
    ("fan_sim", 12, 500_000_000, {"/dfls/fan/thrust": 241, "/dfls/sim/thrust_truth": 241}, False),
    ("ampc_controller", 2**31 - 1, 999_999_999, {f"/dfls/t{i}": 10**i for i in range(9)}, True),
    ("ab", 3, 1, {"/a": 1, "/bc": 22, "/def": 333}, True),  # every string length mod 4
])
def test_cdr_ledger_parse_equals_the_message_parse(node, sec, nsec, counts, extra) -> None:
    msg = _ledger(node, sec, nsec, counts, extra)
    assert parse_ledger_cdr(serialize_message(msg)) == parse_ledger(msg)


def test_cdr_ledger_parse_rejects_malformed_data() -> None:
    data = serialize_message(_ledger("engine_sim", 1, 2, {"/dfls/a": 3}, False))
    for bad in (data[:10], data[:-3], b"\x01\x00" + data[2:], data[:4] + b"\xff" * 40, b""):
        with pytest.raises(ValueError):
            parse_ledger_cdr(bad)


@pytest.mark.parametrize("name,stamp_ns,points", [
    ("/dfls/reference", 0, 21), ("/dfls/reference", 1_797_601_780_204_654_608, 21),
    ("/dfls/controller/prediction", 12_300_000_000, 8), ("/dfls/reference", 5, 1),
])
def test_trajectory_bytes_are_the_trajectory_message(name, stamp_ns, points) -> None:
    """The CDR a preview is published as deserialises to exactly the message
    encode_trajectory builds (the bytes' equality with the middleware's: the bag digests)."""
    import numpy as np
    from rclpy.serialization import deserialize_message

    from dfls_ros.interface import load_interface

    bi = load_interface()
    rng = np.random.default_rng(points)
    values = rng.normal(size=(points, 2)) * [1e3, 1e-2]
    offsets = [k * 100_000_000 + (7 if k == 3 else 0) for k in range(points)]
    msg = bi.encode_trajectory(name, stamp_ns, offsets, values)
    data = bi.encode_trajectory_cdr(name, stamp_ns, offsets, values)
    assert deserialize_message(data, type(msg)) == msg


def test_diagnostics_bytes_are_the_diagnostics_message() -> None:
    """diagnostics_cdr (the controller's status, the ledgers) deserialises to the message
    diag_status would build, and a ledger to what the recorder parses."""
    from rclpy.serialization import deserialize_message

    from dfls_ros.nodes.common import diag_status, diagnostics_cdr

    values = {"mode": "tracking", "solve_ms": 1.23456789, "periods": 42,
              "latency_ms": float("nan"), "estimator_d_x": "[1 -2 3]", "w\u00e9ird": "\u00fc",
              "": "", "abc": "de"}
    data = diagnostics_cdr(1_797_601_780_204_654_608,
                           [(2, "ampc_controller", "safe state", "dfls", values),
                            (0, "b", "", "", {})], frame_id="x")
    msg = deserialize_message(data, DiagnosticArray)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_797_601_780, 204_654_608)
    assert msg.header.frame_id == "x"
    assert msg.status[0] == diag_status("ampc_controller", 2, "safe state", values)
    assert msg.status[1] == DiagnosticStatus(name="b")
    counts = {"/dfls/fan/thrust": 241, "/dfls/sim/thrust_truth": 7}
    ledger = diagnostics_cdr(12_500_000_000, [(0, "fan_sim", "", "", counts)],
                             frame_id="fan_sim")
    assert parse_ledger_cdr(ledger) == ("fan_sim", 12_500_000_000, counts)
    assert parse_ledger(deserialize_message(ledger, DiagnosticArray)) == \
        ("fan_sim", 12_500_000_000, counts)


# ------------------------------------------------------------------- ROS in this process
@pytest.fixture
def context(ros_domain: int):
    """rclpy's default context in this test's domain, every node with lockstep and sim time
    (the nodes below are built as the graph builds them, from their parameters)."""
    import rclpy
    from rclpy.utilities import get_default_context

    rclpy.init(args=["--ros-args", "-p", "lockstep:=true", "-p", "use_sim_time:=true"])
    yield get_default_context()
    rclpy.try_shutdown()


def _spin_until(ex, cond, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    return cond()


def test_lean_executor_serves_every_entity(context) -> None:
    """Subscriptions (drained in order), timers, services, clients' futures, guard
    conditions, an entity created and one destroyed by a callback mid-run."""
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Int32
    from std_srvs.srv import Trigger

    from dfls_ros.nodes.common import LeanExecutor

    node = Node("budget_probe", context=context)
    ex = LeanExecutor(context=context)
    ex.add_node(node)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Int32, "/budget/a", qos)
    got_a, got_b, ticks, guard_hits = [], [], [], []
    state: dict = {}

    def on_a(msg: Int32) -> None:
        got_a.append(msg.data)
        if msg.data == 9:  # swap subscriptions from inside a callback
            node.destroy_subscription(state["sub_a"])
            state["sub_b"] = node.create_subscription(Int32, "/budget/a",
                                                      lambda m: got_b.append(m.data), qos)

    state["sub_a"] = node.create_subscription(Int32, "/budget/a", on_a, qos)
    node.create_timer(0.01, lambda: ticks.append(1),  # (the node is on sim time)
                      clock=Clock(clock_type=ClockType.STEADY_TIME))
    gc = node.create_guard_condition(lambda: guard_hits.append(1))
    node.create_service(Trigger, "/budget/srv",
                        lambda req, resp: (setattr(resp, "success", True),
                                           setattr(resp, "message", "served"))[-1] or resp)
    client = node.create_client(Trigger, "/budget/srv")
    try:
        assert _spin_until(ex, lambda: pub.get_subscription_count() == 1)
        for i in range(10):
            pub.publish(Int32(data=i))
        assert _spin_until(ex, lambda: len(got_a) == 10 and "sub_b" in state)
        assert got_a == list(range(10))
        assert _spin_until(ex, lambda: pub.get_subscription_count() == 1)  # the new one
        for i in range(10, 15):
            pub.publish(Int32(data=i))
        assert _spin_until(ex, lambda: len(got_b) == 5)
        assert got_b == list(range(10, 15)) and got_a == list(range(10))  # old one is gone
        assert _spin_until(ex, lambda: len(ticks) >= 5)
        gc.trigger()
        assert _spin_until(ex, lambda: guard_hits == [1])
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(Trigger.Request())
        ex.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.done() and future.result().message == "served"
        future = client.call_async(Trigger.Request())  # and on the lean path itself
        assert _spin_until(ex, future.done)
        assert future.result().success
    finally:
        ex.shutdown()
        node.destroy_node()


def test_prepared_lockstep_samples_are_the_samples_of_the_tick(context) -> None:
    """Two lockstep engine_sims in one process get the same ticks and commands, as the graph
    delivers them: a command changing every tick; a repeated tick (sim_clock's retry: the
    samples are sent again) followed by the command and its resend (the controller's answer
    to the repeated samples), once with the resend after the next tick's /clock; a missed
    command (the clock advanced on its timeout), then the late command and the tick's own,
    different one; and, for the first engine only, commands that arrive before the /clock of
    their tick (the controller ran on samples published ahead). One prepares the next tick's
    samples after each command and publishes them at once (work ahead of the clock), the
    other computes them at the tick. Every message either publishes (samples,
    acknowledgements, ledgers) is identical (every field, exactly) and in the same order; the
    first publishes the next tick's samples before that tick's /clock, except after a
    repeated tick or a missed command and the tick after it; and /diagnostics report the
    sample of the tick in force, not the plant prepared or published ahead of it."""
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock

    from dfls_ros.interface import load_interface
    from dfls_ros.nodes.engine_sim import EngineSim
    from dfls_ros.nodes.sim_clock import parse_ledger_cdr

    bi = load_interface()
    engines, logs = [], []
    diag_logs: dict = {}
    for _ in range(2):
        e = EngineSim()
        diag_logs[e] = []
        e.diag_pub.publish = diag_logs[e].append
        log: list[tuple[str, Any]] = []
        for pub in [*e.pubs.values(), e.fan_pub, e.truth_pub, e.lockstep.ready_pub,
                    e.lockstep.ledger_pub]:
            publish = pub.publish

            def recording(msg, publish=publish, topic=pub.topic_name, log=log) -> None:
                log.append((topic, msg))  # fields compare exactly (serialize_message leaves
                # the CDR padding uninitialised, so its bytes are no test)
                publish(msg)

            pub.publish = recording
        engines.append(e)
        logs.append(log)
    ahead, reference = engines
    reference._prepare = lambda: None  # computes every sample at its tick
    reference._run_ahead = lambda: False

    def clock(t: int) -> Clock:
        c = Clock()
        c.clock.sec, c.clock.nanosec = divmod(t, 1_000_000_000)
        return c

    def cmd(k: int) -> Any:
        return bi.encode("/dfls/cmd/actuators", {"throttle_cmd": 0.08 + 0.004 * (k % 17),
                                                 "fuel_flow_cmd": 0.0012 + 1e-5 * k})

    def stamps_out(log: list, since: int) -> set[int]:
        return {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                for topic, m in log[since:] if topic == "/dfls/sim/truth"}

    missed = (12, 28)         # no command for these ticks (the clock's timeout)
    early = range(18, 24)     # the first engine gets these ticks' commands before the clock
    published_ahead = []
    try:
        for k in range(40):
            t = k * 100_000_000
            n0 = len(logs[0])
            for e in engines:
                if not (e is ahead and k in early):
                    e.clock_callback(clock(t))
                if k in (7, 32):
                    e.clock_callback(clock(t))   # a repeated tick (sim_clock's retry)
                if k in missed:
                    continue
                if k - 1 in missed:
                    e.command_callback(cmd(k - 1))  # the late command, then the tick's own
                if k == 33:  # the resend for tick 32's repeat, after /clock 33 (review: it
                    e.command_callback(cmd(32))  # was taken as 33's and run ahead with)
                e.command_callback(cmd(k))
                if k == 7:
                    e.command_callback(cmd(k))  # the controller's resend for the repeat
                if e is ahead and k in early:
                    e.clock_callback(clock(t))  # its /clock after its command
            # the next tick's samples are out after this tick's command, before its /clock
            published_ahead.append((t + 100_000_000) in stamps_out(logs[0], n0))
            if k % 5 == 4:  # /diagnostics: the plant time and output of the tick's sample
                for e in engines:
                    e.diagnostics_callback()
        assert ahead.counts["lockstep_prepared_samples"] >= 70
        assert ahead.counts["lockstep_prepare_mismatches"] == 0
        assert reference.counts["lockstep_prepared_samples"] == 0
        assert ahead.counts["lockstep_missed_commands"] == 2
        # per topic the same messages in the same order (the order across topics differs:
        # the engine working ahead sends the fan shaft first), and beyond them only tick
        # 4.0 s's samples, published ahead after its command
        by_topic = [{}, {}]
        for i, log in enumerate(logs):
            for topic, m in log:
                by_topic[i].setdefault(topic, []).append(m)
        assert sum(map(len, by_topic[1].values())) > 500
        assert by_topic[0].keys() == by_topic[1].keys()
        for topic, ms in by_topic[1].items():
            extra = by_topic[0][topic][len(ms):]
            assert by_topic[0][topic][:len(ms)] == ms, topic
            assert len(extra) == (0 if topic.startswith(("/lockstep", "/dfls/sim/ready"))
                                  else 2), topic
            assert all(m.header.stamp.sec == 4 or m.header.stamp.nanosec == 950_000_000
                       for m in extra), topic
        assert ahead.counts["lockstep_prepare_redone"] == 3  # the late commands' ticks, 33
        # held: tick 0 (nothing prepared yet), a repeated tick and the one after it, a missed
        # command's tick and the one after it
        held = {0, 7, 8, 32, 33, *missed, *(m + 1 for m in missed)}
        assert [k for k, a in enumerate(published_ahead) if not a] == sorted(held)
        assert ahead.counts["lockstep_ticks_ahead"] == 40 - len(held)
        ledgers = [parse_ledger_cdr(m) for topic, m in logs[0] if topic == "/lockstep/ledger"]
        truth_count = [c["/dfls/sim/truth"] for _node, _t, c in ledgers]
        assert truth_count[:3] == [1, 3, 5]  # each ledger counts its tick's samples only
        diags = [deserialize_message(m, DiagnosticArray) for e in engines
                 for m in diag_logs[e]]
        assert len(diags) == 16
        for d in diags:
            kv = {v.key: v.value for v in d.status[0].values}
            t = float(kv["plant_time_s"])
            truth = [m for topic, m in logs[0] if topic == "/dfls/sim/truth"
                     and m.header.stamp.sec * 1e9 + m.header.stamp.nanosec == round(t * 1e9)]
            assert truth, kv["plant_time_s"]  # a published sample's time
            assert float(kv["thrust_n"]) == pytest.approx(truth[0].position[3], rel=1e-5)
        ticks = [float({v.key: v.value for v in d.status[0].values}["plant_time_s"])
                 for d in diags[:8]]
        assert ticks == pytest.approx([0.4 + 0.5 * i for i in range(8)], abs=1e-9)
    finally:
        for e in engines:
            e.destroy_node()


def test_lean_executor_exits_cleanly_when_shutdown_races_a_round(context) -> None:
    """SIGINT shuts the context down between a round's wait and its takes/callbacks (seen
    once: a take on a destroyed handle raised RuntimeError and the node exited 1). An error
    raised there after shutdown is a clean exit (ExternalShutdownException, as rclpy's
    executor makes it); the same error with the context alive still propagates."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Int32

    from dfls_ros.nodes.common import LeanExecutor

    node = Node("shutdown_race_probe", context=context)
    ex = LeanExecutor(context=context)
    ex.add_node(node)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Int32, "/budget/race", qos)
    seen: list[int] = []

    def on_msg(msg: Int32) -> None:
        seen.append(msg.data)
        if msg.data == 2:  # the shutdown lands inside the round
            rclpy.shutdown(context=context)
        raise RuntimeError("Unable to convert call argument '0' to Python object")

    node.create_subscription(Int32, "/budget/race", on_msg, qos)
    try:
        assert _spin_until(ex, lambda: pub.get_subscription_count() == 1)
        pub.publish(Int32(data=1))
        with pytest.raises(RuntimeError, match="convert call argument"):
            _spin_until(ex, lambda: bool(seen))
        pub.publish(Int32(data=2))
        with pytest.raises(ExternalShutdownException):
            _spin_until(ex, lambda: len(seen) > 1)
        assert seen == [1, 2]
    finally:
        ex.shutdown()
        node.destroy_node()


@pytest.fixture
def rt_context(ros_domain: int):
    """rclpy's default context in this test's domain, nodes in real time (defaults)."""
    import rclpy
    from rclpy.utilities import get_default_context

    rclpy.init(args=[])
    yield get_default_context()
    rclpy.try_shutdown()


@pytest.mark.realtime  # a timer's phase on the wall clock
def test_real_time_samples_are_on_the_grid_with_the_timer_in_phase(rt_context) -> None:
    """engine_sim in real time: every sample is stamped on the 50 ms grid, the sample timer's
    calls are on that grid within 0.1 ms (its phase comes from its creation, not from a
    one-shot timer's wake-up, which put every sample 0.2-0.5 ms late)."""
    from dfls_ros.nodes.common import LeanExecutor
    from dfls_ros.nodes.engine_sim import EngineSim

    e = EngineSim()
    stamps: list[int] = []
    phase: list[int] = []
    publish = e.fan_pub.publish

    def on_fan(msg) -> None:
        stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        publish(msg)

    e.fan_pub.publish = on_fan
    callback = e.grid.callback

    def timed() -> None:
        callback()
        phase.append(e.grid.phase_error_ns())

    e.grid.callback = timed
    e.grid.align()  # again, now with the wrapped callback
    aligned = e.grid.alignments
    ex = LeanExecutor(context=rt_context)
    ex.add_node(e)
    try:
        assert _spin_until(ex, lambda: len(phase) >= 12, timeout=5.0)
        assert all(s % 50_000_000 == 0 for s in stamps[1:]), stamps  # [0]: the start sample
        assert max(phase[1:]) <= 100_000, phase
        # in phase, the timer is kept: re-creating it on every sample (a phase error read
        # against a stale now) wakes the executor and cuts its round short each time
        assert e.grid.alignments - aligned <= 1, e.grid.alignments
        # a command arriving while the plant is prepared up to the next instant: the
        # watchdog counts from the newest published sample, not from the prepared time
        assert _spin_until(ex, lambda: e.rt_prepared is not None, timeout=5.0)
        # the instant's fan shaft is out already, ahead of its instant (fan_sim holds its
        # reading until then); the other messages of that sample wait for the instant
        assert stamps[-1] == e.rt_prepared[0] > e.get_clock().now().nanoseconds
        assert all(pub is not e.fan_pub for pub, _ in e.rt_prepared[1])
        from dfls_ros.interface import load_interface

        e.command_callback(load_interface().encode(
            "/dfls/cmd/actuators", {"throttle_cmd": 0.2, "fuel_flow_cmd": 0.002}))
        assert e.last_cmd_ns == e.sent_out[0] < e.t_ns, (e.last_cmd_ns, e.t_ns)
    finally:
        ex.shutdown()
        e.destroy_node()


def test_lean_executor_reraises_task_errors_keeps_guard_triggers_and_times_out(context) -> None:
    """As rclpy's executor: an exception in a task (create_task, a future's done callback)
    comes out of spin_once; a guard condition triggered in a round that an entity created by
    a callback cuts short still runs its callback (the wait consumed the trigger); shutdown
    (timeout_sec) returns False while a callback is still running."""
    import threading

    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Int32

    from dfls_ros.nodes.common import LeanExecutor

    node = Node("task_probe", context=context)
    ex = LeanExecutor(context=context)
    ex.add_node(node)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Int32, "/budget/cut", qos)
    hits: list[int] = []
    release = threading.Event()
    entered = threading.Event()

    def on_msg(msg: Int32) -> None:
        if msg.data == 1:  # a new entity: the executor is woken and cuts this round short
            node.create_timer(3600.0, lambda: None)
        else:  # blocks until released (bounded), for the shutdown timeout
            entered.set()
            release.wait(10.0)

    node.create_subscription(Int32, "/budget/cut", on_msg, qos)
    gc = node.create_guard_condition(lambda: hits.append(1))

    def boom() -> None:
        raise ValueError("task failed")

    try:
        ex.create_task(boom)
        with pytest.raises(ValueError, match="task failed"):
            _spin_until(ex, lambda: False, timeout=2.0)
        assert _spin_until(ex, lambda: pub.get_subscription_count() == 1)
        pub.publish(Int32(data=1))
        gc.trigger()
        assert _spin_until(ex, lambda: hits == [1], timeout=5.0), hits
        spinner = threading.Thread(target=lambda: _spin_until(ex, entered.is_set, 10.0))
        spinner.start()
        pub.publish(Int32(data=2))
        assert entered.wait(10.0)
        assert ex.shutdown(timeout_sec=0.2) is False  # the callback is still running
        release.set()
        spinner.join(10.0)
        assert not spinner.is_alive()
        assert ex._plan is None  # the round that outlived the shutdown released its handles
        assert ex.shutdown(timeout_sec=5.0) is True
    finally:
        release.set()
        ex.shutdown()
        node.destroy_node()


def _clock_msg(t: int) -> Any:
    from rosgraph_msgs.msg import Clock

    c = Clock()
    c.clock.sec, c.clock.nanosec = divmod(t, 1_000_000_000)
    return c


def test_ledger_counts_the_work_of_its_tick_when_the_node_works_ahead(context) -> None:
    """A participant that has done the work of later samples before /clock reaches their
    tick (fan_sim and the controller on samples engine_sim published ahead, or its /clock
    late in its queue) sends, for tick t, the counts after its work for t, not all it has
    published: the recorder dates each message by the first ledger that counts it. A
    repeated sample of a finished tick sends that tick's ledger again, counting the resend."""
    from rclpy.node import Node
    from std_msgs.msg import Header

    from dfls_ros.nodes.sim_clock import LockstepParticipant, parse_ledger_cdr

    node = Node("fan_sim", context=context)
    pub = node.create_publisher(Header, "/budget/thrust", 10)
    part = LockstepParticipant(node, [pub], ack=False, works_at=lambda t: True)
    ledgers: list[tuple[int, int]] = []
    send = part.ledger_pub.publish
    part.ledger_pub.publish = lambda data: (ledgers.append(parse_ledger_cdr(data)[1:]), send(data))
    ms = 50_000_000

    def work(k: int) -> None:  # the sample k * 50 ms: one message, then progress
        pub.publish(Header())
        part.progress(k * ms)

    try:
        part._clock_callback(_clock_msg(0))
        work(0)
        work(1), work(2), work(3), work(4)          # ticks 0.1 and 0.2 before /clock 0.1
        part._clock_callback(_clock_msg(2 * ms))
        part._clock_callback(_clock_msg(2 * ms))    # a repeated tick: nothing new
        part._clock_callback(_clock_msg(4 * ms))
        work(4)                                     # a repeated sample of tick 0.2
        work(5)                                     # tick 0.3's, before its /clock
        assert [(t, c["/budget/thrust"]) for t, c in ledgers] == [
            (0, 1), (100_000_000, 3), (200_000_000, 5), (200_000_000, 6)]
        for k in range(6, 600, 2):  # a long run: the tick snapshots stay few (review: one
            part._clock_callback(_clock_msg(k * ms))  # was kept per tick, for ever)
            work(k), work(k + 1)
        assert len(part.marks) <= 3, len(part.marks)
    finally:
        node.destroy_node()


def test_recorder_acknowledges_every_tick_once_with_the_clock_a_tick_ahead(context,
                                                                           tmp_path) -> None:
    """sim_clock publishes tick t + 1 once the recorder has acknowledged t - 1 (``lagging``):
    the recorder must acknowledge t as soon as t is complete although /clock is at t + 1 and
    messages of t + 1 are still missing, each tick once and in order (the bag records the
    acknowledgements), log every message at its tick, and drop (and count) the work a node
    published for a tick the clock never reached."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Header

    from dfls_ros.bag import BagReader
    from dfls_ros.bag.recorder import McapRecorder, recorded_sequence
    from dfls_ros.nodes.common import LeanExecutor
    from dfls_ros.nodes.sim_clock import LOCKSTEP_QOS, READY_TOPIC, LockstepParticipant

    rec = McapRecorder(parameter_overrides=[
        Parameter("output", value=str(tmp_path / "bag")),
        Parameter("lockstep_nodes", value=["engine_sim", "ampc_controller"])])
    engine, ctrl, clk = (Node(n, context=context) for n in ("engine_sim", "ampc_controller",
                                                            "sim_clock"))
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    shaft = engine.create_publisher(Header, "/dfls/budget/shaft", reliable)
    cmd = ctrl.create_publisher(Header, "/dfls/budget/cmd", reliable)
    pe = LockstepParticipant(engine, [shaft])
    pc = LockstepParticipant(ctrl, [cmd], ack=False)
    clock_pub = clk.create_publisher(Clock, "/clock", reliable)
    acks: list[int] = []
    clk.create_subscription(Header, READY_TOPIC, lambda h: acks.append(
        h.stamp.sec * 10**9 + h.stamp.nanosec) if h.frame_id == "mcap_recorder" else None,
        LOCKSTEP_QOS)
    ex = LeanExecutor(context=context)
    for n in (rec, engine, ctrl, clk):
        ex.add_node(n)
    tick = 100_000_000

    def msg(pub, t: int) -> None:
        h = Header()
        h.stamp.sec, h.stamp.nanosec = divmod(t, 1_000_000_000)
        pub.publish(h)

    try:
        assert _spin_until(ex, lambda: rec._lockstep.ready_pub is not None, timeout=20.0)
        assert _spin_until(ex, lambda: clock_pub.get_subscription_count() >= 1)
        clock_pub.publish(_clock_msg(0))
        msg(shaft, 0), pe.done(0), msg(cmd, 0), pc.done(0)
        assert _spin_until(ex, lambda: acks == [0])
        clock_pub.publish(_clock_msg(tick))
        msg(shaft, tick), msg(cmd, tick)
        clock_pub.publish(_clock_msg(2 * tick))  # the clock a tick ahead of the recorder
        pe.done(tick), pc.done(tick)
        msg(shaft, 2 * tick), pe.done(2 * tick)
        msg(shaft, 3 * tick)                       # the engine's work ahead (tick 0.3)
        assert _spin_until(ex, lambda: len(acks) >= 2)
        assert acks == [0, tick]                   # 0.2 lacks the controller's command
        msg(cmd, 2 * tick), pc.done(2 * tick)
        assert _spin_until(ex, lambda: len(acks) >= 3)
        msg(cmd, 3 * tick)                         # the controller's work ahead
        assert _spin_until(ex, lambda: rec._lockstep.received["/dfls/budget/cmd"] == 4)
        assert acks == [0, tick, 2 * tick]
    finally:
        rec.finish()
        for n in (rec, engine, ctrl, clk):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
    seq = recorded_sequence(tmp_path / "bag")
    logs = {topic: [log for t, log, _ in seq if t == topic]
            for topic in ("/dfls/budget/shaft", "/dfls/budget/cmd")}
    assert logs == {"/dfls/budget/shaft": [0, tick, 2 * tick],
                    "/dfls/budget/cmd": [0, tick, 2 * tick]}
    custom = BagReader(tmp_path / "bag").custom_data
    assert custom["recorder_lost_messages"] == "0"
    assert '"ahead_dropped": 2' in custom["recorder_lockstep"]


def test_lockstep_keep_last_writers_hold_the_ticks_the_recorder_may_lag(context) -> None:
    """The controller's command and prediction of tick k go out (on samples published ahead)
    once the clock has published k - 1, i.e. once the recorder has acknowledged k - 2 (it
    lags a tick): those of k - 1 may not be taken yet, and a reliable keep-last(1) writer
    would drop them from the bag. In lockstep these writers keep more. The same for the
    preview of tick k: it goes out at /clock k, published once the recorder has acknowledged
    k - 2, so k - 1's may not be taken yet either (review: the docs said k - 1)."""
    from dfls_ros.nodes.ampc_controller import AmpcController
    from dfls_ros.nodes.reference_profile import ReferenceProfile

    ctrl, ref = AmpcController(), ReferenceProfile()
    try:
        for pub in (ctrl.cmd_pub, ctrl.pred_pub, ref.pub):
            assert pub.qos_profile.depth >= 2, pub.topic_name
    finally:
        ctrl.destroy_node()
        ref.destroy_node()


def test_sim_clock_lets_a_lagging_participant_acknowledge_a_tick_late() -> None:
    """Tick t + 1 may be published once the others have acknowledged t and a ``lagging``
    one (the recorder) t - 1; the recorder is lagging by default."""
    from dfls_ros.nodes.sim_clock import PARAMS, tick_acked

    assert PARAMS["lagging"][0] == ["mcap_recorder"]
    who, lag, t, step = ["engine_sim", "mcap_recorder"], ["mcap_recorder"], 200, 100
    assert tick_acked({"engine_sim": 200, "mcap_recorder": 100}, who, lag, t, step)
    assert not tick_acked({"engine_sim": 200, "mcap_recorder": 100}, who, [], t, step)
    assert not tick_acked({"engine_sim": 200, "mcap_recorder": 0}, who, lag, t, step)
    assert not tick_acked({"engine_sim": 100, "mcap_recorder": 200}, who, lag, t, step)
    assert not tick_acked({"mcap_recorder": 200}, who, lag, t, step)


def test_real_time_force_meter_reading_ahead_of_its_instant_is_published_at_it(
        rt_context) -> None:
    """fan_sim in real time: a shaft sample stamped ahead of the node clock (engine_sim sends
    the control instant's fan shaft once it has prepared it) gives the same reading as at
    once, held and published by the grid timer at its instant, not before; a newer sample
    releases a held one first (the order stays); the held sample sent again releases it once."""
    from sensor_msgs.msg import JointState

    from dfls_ros.nodes.common import LeanExecutor
    from dfls_ros.nodes.fan_sim import FanSim

    fans = [FanSim(), FanSim()]
    fans[1].grid = None  # publishes every reading at once
    out: list[list[tuple[int, Any]]] = [[], []]
    for f, log in zip(fans, out, strict=True):
        publish = f.pub.publish
        f.pub.publish = lambda m, f=f, log=log, publish=publish: (
            log.append((f.get_clock().now().nanoseconds, m)), publish(m))
    ex = LeanExecutor(context=rt_context)
    ex.add_node(fans[0])

    def shaft(t: int, speed: float) -> JointState:
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t, 1_000_000_000)
        m.velocity = [speed]
        return m

    try:
        now = fans[0].get_clock().now().nanoseconds
        t0 = (now // 100_000_000 + 1) * 100_000_000  # the next control instant
        for f in fans:
            f.shaft_callback(shaft(t0, 300.0))
        assert out[0] == [] and fans[0].held is not None and len(out[1]) == 1
        assert _spin_until(ex, lambda: len(out[0]) == 1, timeout=5.0)
        assert out[0][0][0] >= t0  # at its instant, not before
        for f in fans:  # held, then released by a newer sample before it is handled
            f.shaft_callback(shaft(t0 + 200_000_000, 310.0))
            f.shaft_callback(shaft(t0 + 250_000_000, 311.0))
        assert [m for _, m in out[0]] == [m for _, m in out[1]][:2]
        assert len(out[0]) == 2 and fans[0].held is not None and fans[0].held_readings == 3
        # the held sample sent again at its time (engine_sim discarded its prepared instant):
        # its reading is published once (review: it went out twice)
        fans[0].shaft_callback(shaft(t0 + 250_000_000, 311.0))
        assert len(out[0]) == 3 and fans[0].held is None
        assert out[0][2][1] == out[1][2][1]
    finally:
        ex.shutdown()
        for f in fans:
            f.destroy_node()
