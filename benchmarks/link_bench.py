"""Bench link security overhead (issue 15). Prints JSON.

* ``hmac_us``: the tag itself, HMAC-SHA256 over a frame's header + payload (stdlib ``hmac``),
  per frame type (SETPOINT 38 signed bytes, TELEMETRY 82, DIAG 194).
* ``encode_us`` / ``decode_us``: a whole frame through the link endpoints (tag + CRC; session,
  tag and replay window on receive) against the same frame through the CRC-only path (the
  observer decoder, no verifier; encode without the tag estimated as encode minus HMAC).
* ``added_latency_us``: what authentication adds to one hop (sender's tag + receiver's
  verification), p50 and p99, and for context the round trip of an authenticated
  SETPOINT -> ACK over loopback UDP sockets (one process; the link's own code both ends).

Percentiles over many calls; ``--smoke``: few calls, same code paths.
"""

from __future__ import annotations

import argparse
import json
import socket
import time

import numpy as np

from dfls_ros.drivers import protocol as p
from dfls_ros.drivers.link import DeviceEndpoint, HostEndpoint
from dfls_ros.drivers.link_auth import KeyRing, compute_tag
from dfls_ros.drivers.protocol import FrameType

KEY = bytes(range(32))


def _pct(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean()), "n": int(a.size)}


def _timed(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _pair() -> tuple[DeviceEndpoint, HostEndpoint]:
    ring = KeyRing({1: KEY}, 1)
    dev, host = DeviceEndpoint(ring), HostEndpoint(ring)
    (hello,) = dev.decoder.feed_datagram(host.hello())
    (ch,) = host.decoder.feed_datagram(dev.answer_hello(hello.payload))
    dev.decoder.feed_datagram(host.accept_challenge(ch.payload))
    return dev, host


PAYLOADS = {
    "SETPOINT": (FrameType.SETPOINT, p.Setpoint(0.42, 0.0033)),
    "TELEMETRY": (FrameType.TELEMETRY,
                  p.Telemetry(612.5, 41.25, 0.82, 784.5, 65000.0, 0.355, 0.0031, 1)),
    "DIAG": (FrameType.DIAG, p.Diag(1, 0, {k: i for i, k in enumerate(p.DIAG_COUNTERS)})),
}


def _frame_cost(tx, rx, ftype: FrameType, payload: p.Payload, n: int) -> dict:
    frame = tx.encode(ftype, payload)[1]
    signed = frame[:p.HEADER_SIZE + p.PAYLOAD_SIZE[ftype]]
    key = tx.session.tx_key
    hmac_s = _timed(lambda: compute_tag(key, signed), n)
    enc_s = _timed(lambda: tx.encode(ftype, payload), n)
    frames = iter([tx.encode(ftype, payload)[1] for _ in range(2 * n)])
    before = rx.decoder.stats.rx_frames
    dec_s = _timed(lambda: rx.decoder.feed_datagram(next(frames)), n)
    assert rx.decoder.stats.rx_frames - before == n, "frames were rejected"
    obs = p.StreamDecoder()
    obs_s = _timed(lambda: obs.feed_datagram(next(frames)), n)
    h, d, o = (float(np.median(x)) for x in (hmac_s, dec_s, obs_s))
    return {"frame_bytes": len(frame), "hmac_us": _pct(hmac_s), "encode_us": _pct(enc_s),
            "decode_verify_us": _pct(dec_s), "decode_crc_only_us": _pct(obs_s),
            "added_per_hop_us_p50": (h + (d - o)) * 1e6}


def frame_costs(n: int) -> dict:
    dev, host = _pair()
    out = {}
    for name, (ftype, payload) in PAYLOADS.items():
        tx, rx = (host, dev) if ftype == FrameType.SETPOINT else (dev, host)
        out[name] = _frame_cost(tx, rx, ftype, payload, n)
    return out


def round_trip(n: int) -> dict:
    """SETPOINT host -> device, ACK device -> host, over two loopback UDP sockets."""
    dev, host = _pair()
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    a.settimeout(1.0)
    b.settimeout(1.0)
    rtt, verify = [], []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            seq, data = host.encode(FrameType.SETPOINT, p.Setpoint(0.4, 0.003))
            a.sendto(data, b.getsockname())
            got, _ = b.recvfrom(2048)
            t1 = time.perf_counter()
            (f,) = dev.decoder.feed_datagram(got)
            ack = dev.encode(FrameType.ACK, p.Ack(f.seq, int(f.type), True, 0, 1))[1]
            t2 = time.perf_counter()
            b.sendto(ack, a.getsockname())
            back, _ = a.recvfrom(2048)
            t3 = time.perf_counter()
            (r,) = host.decoder.feed_datagram(back)
            t4 = time.perf_counter()
            assert r.payload.acked_seq == seq
            rtt.append(t4 - t0)
            verify.append((t2 - t1) + (t4 - t3))
    finally:
        a.close()
        b.close()
    return {"rtt_us": _pct(rtt), "rx_processing_us_both_ends": _pct(verify)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--smoke", action="store_true", help="few calls, same code paths")
    a = ap.parse_args()
    n = 200 if a.smoke else 20000
    doc: dict = {"smoke": a.smoke, "tag_bytes": p.TAG_SIZE}
    for name, fn, k in (("per_frame", frame_costs, n), ("round_trip", round_trip, n // 10)):
        try:
            doc[name] = fn(k)
        except Exception as exc:  # noqa: BLE001 - reported, the smoke test rejects it
            doc[name] = {"error": f"{type(exc).__name__}: {exc}"}
    pf = doc.get("per_frame", {})
    if "SETPOINT" in pf:
        doc["summary"] = {
            "hmac_us_per_frame_p50": {k: v["hmac_us"]["p50"] for k, v in pf.items()},
            "added_latency_us_per_hop_p50": {k: v["added_per_hop_us_p50"]
                                             for k, v in pf.items()},
        }
    print(json.dumps(doc, indent=2, allow_nan=False))


if __name__ == "__main__":
    main()
