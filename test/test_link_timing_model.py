"""benchmarks/link_timing_model.py runs a late period at the sample deadline by the node's
rule (AmpcController._would_predict): only if the period will step from the prediction; else
it waits for max_wait_s (docs/bench_protocol.md, the model's A/B)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

MODEL = Path(__file__).resolve().parents[1] / "benchmarks" / "link_timing_model.py"


def test_the_model_runs_a_period_at_the_deadline_only_if_it_predicts():
    """Armed at 3 s after idling disarmed (the bench does not follow before), 30 % loss: some
    late periods run at the deadline, and every one of them steps from the prediction."""
    spec = importlib.util.spec_from_file_location("link_timing_model", MODEL)
    model = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(model)
    r = model.run(0.0123, 106, loss=0.3, guard=0.002, paired=True, arm_at=3.0, duration=8.0)
    assert r["deadline_periods"] > 5 and r["deadline_unpredicted"] == 0, r
    assert r["late_periods"] > r["deadline_periods"]  # the others waited for max_wait_s
