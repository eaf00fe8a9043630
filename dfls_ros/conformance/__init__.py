"""``dfls-conformance``: a conformance kit for bench drivers (issue 17, docs/bench_driver.md).

Run against a live bench side on a ROS domain (the simulated bench, the device bench or a real
driver) with no controller running, the kit plays the controller's role itself and checks the
bench interface contract (``config/bench_interface.yaml``) clause by clause:

* :mod:`dfls_ros.conformance.clauses`: the numbered clauses, each citing the contract, and
  their evaluation from recorded observations (no ROS): the table and data in ``model``, the
  checks in ``passive`` (C1-C3) and ``active`` (C4-C7);
* :mod:`dfls_ros.conformance.probe`: the rclpy node that observes the bench and commands it;
* :mod:`dfls_ros.conformance.runner`: the fixed, safe command sequence and the command line;
* :mod:`dfls_ros.conformance.report`: the table, the JSON and the Markdown reports;
* :mod:`dfls_ros.conformance.benches`: starts the project's own benches (``--launch``).
"""

from dfls_ros.conformance.clauses import CLAUSES, Clause, Result, Semantics

__all__ = ["CLAUSES", "Clause", "Result", "Semantics"]
