"""Helpers for the bag tests: recorder/player/publisher processes, independent decoding."""

from __future__ import annotations

import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from proc_utils import output, start_process, wait_for

HERE = Path(__file__).resolve().parent
BAG_PUB = HERE / 'bag_pub.py'


def start_recorder(env: dict[str, str], out: Path, **params: Any) -> subprocess.Popen:
    """``mcap_recorder`` process writing ``out``; ``params`` become ``-p k:=v``."""
    args = [sys.executable, '-m', 'dfls_ros.bag.recorder', '--ros-args',
            '-p', f'output:={out}']
    for k, v in params.items():
        if isinstance(v, (list, tuple)):
            v = '[' + ','.join(f"'{x}'" for x in v) + ']'
        args += ['-p', f'{k}:={v}']
    return start_process(args, env=env)


def start_publisher(env: dict[str, str], topic: str, type_name: str = 'std_msgs/msg/Float64',
                    qos: str = 'reliable', rate: float = 100.0, count: int = 100,
                    wait_subs: int = 1, linger: float = 0.0,
                    timeout: float = 30.0) -> subprocess.Popen:
    """``test/bag_pub.py`` process (see its docstring)."""
    return start_process(
        [sys.executable, str(BAG_PUB), '--topic', topic, '--type', type_name, '--qos', qos,
         '--rate', str(rate), '--count', str(count), '--wait-subs', str(wait_subs),
         '--linger', str(linger), '--timeout', str(timeout)], env=env)


def start_player(env: dict[str, str], bag: Path, *args: str) -> subprocess.Popen:
    """``bag_player`` process."""
    return start_process([sys.executable, '-m', 'dfls_ros.bag.player', str(bag), *args],
                         env=env)


def wait_output(proc: subprocess.Popen, text: str, timeout: float = 30.0) -> None:
    """Wait until ``text`` appears in the process's stdout or stderr (bounded)."""
    def seen() -> bool:
        out, err = output(proc)
        if text in out or text in err:
            return True
        if proc.poll() is not None:
            out, err = output(proc)
            if text in out or text in err:
                return True
            raise AssertionError(f'process exited ({proc.returncode}) before printing {text!r}:'
                                 f'\n{out}\n{err}')
        return False

    wait_for(seen, timeout, message=lambda: f'{text!r} from {proc.args!r}: {output(proc)}')


def wait_exit(proc: subprocess.Popen, timeout: float = 30.0) -> int:
    """Wait for a process to exit by itself (bounded); returns its code."""
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(f'{proc.args!r} did not exit in {timeout} s: {output(proc)}') \
            from None


def rosbags_decode(bag: Path) -> tuple[dict[str, list[Any]], dict[str, int], dict[str, str]]:
    """Decode every message of ``bag`` with ``rosbags`` (independent of our reader).

    Returns (topic -> decoded messages in order, topic -> metadata.yaml count, topic -> type).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    msgs: dict[str, list[Any]] = defaultdict(list)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, _t, raw in reader.messages():
            msgs[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    return dict(msgs), counts, types


def assert_close_tree(got: Any, want: Any, path: str = "") -> None:
    """Same keys and values, floats to 1e-9 (None for NaN in strict JSON)."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), (path, got, want)
        for k in want:
            assert_close_tree(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, float) and not isinstance(want, bool):
        if math.isnan(want):
            assert got is None or math.isnan(got), path
        else:
            assert got == pytest.approx(want, rel=1e-9, abs=1e-12), path
    else:
        assert got == want, path
