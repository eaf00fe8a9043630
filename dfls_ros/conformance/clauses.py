"""The conformance clauses and their evaluation (no ROS: observations in, verdicts out).

Every clause has a number, a one-line statement and the place in the contract
(``config/bench_interface.yaml``) it checks. :func:`evaluate` turns what the probe recorded
(:class:`Observation`) into :class:`Result` rows, one per clause and subject (topic or signal):

``pass`` / ``fail``; ``n/a`` (not applicable: ``--passive``, or the bench does not expose
arming); ``blocked`` (a clause it depends on failed, named in ``detail``: e.g. no data of the
declared type, so its rate cannot be measured). Messages are decoded only by
:meth:`dfls_ros.interface.BenchInterface.decode_checked` (in the probe); timing clauses read the
raw header, so a value fault never hides a timing fault and vice versa.

The clause table and the data live in :mod:`dfls_ros.conformance.model`, the checks in
:mod:`dfls_ros.conformance.passive` (C1-C3) and :mod:`dfls_ros.conformance.active` (C4-C7);
this module is the public API.
"""

from __future__ import annotations

from collections.abc import Sequence

from dfls_ros.conformance.active import active, reached
from dfls_ros.conformance.model import (
    CLAUSES,
    LAYOUT_REASONS,
    VERDICTS,
    Clause,
    ConformanceError,
    Endpoint,
    Graph,
    Observation,
    Phase,
    Result,
    Sample,
    Semantics,
    Settings,
)
from dfls_ros.conformance.passive import passive
from dfls_ros.interface import BenchInterface

__all__ = ["CLAUSES", "LAYOUT_REASONS", "VERDICTS", "Clause", "ConformanceError", "Endpoint",
           "Graph", "Observation", "Phase", "Result", "Sample", "Semantics", "Settings",
           "evaluate", "mandatory_failures", "reached"]


def evaluate(obs: Observation, bi: BenchInterface, sem: Semantics,
             st: Settings | None = None) -> list[Result]:
    """Every clause's verdict from one observation, in clause order (per-topic clauses keep
    the contract's topic order)."""
    st = st or Settings()
    out = passive(obs, bi, sem, st) + active(obs, bi, sem, st)
    order = list(CLAUSES)
    return sorted(out, key=lambda r: order.index(r.clause))


def mandatory_failures(results: Sequence[Result]) -> list[Result]:
    return [r for r in results if r.verdict == "fail" and CLAUSES[r.clause].mandatory]
