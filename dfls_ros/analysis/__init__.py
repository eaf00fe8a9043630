"""Offline analysis of recorded bench runs (``dfls-analyze``).

Modules: :mod:`~dfls_ros.analysis.extract` (bag -> time-aligned signals through the bench
interface contract), :mod:`~dfls_ros.analysis.report` (the ``dfls-sim`` metrics, paper-style
figures, Markdown report), :mod:`~dfls_ros.analysis.cli` (the console script).
"""

from dfls_ros.analysis.extract import AnalysisError, BagSignals, extract_bag
from dfls_ros.analysis.report import Analysis, analyze, bag_metrics, write_report

__all__ = ["Analysis", "AnalysisError", "BagSignals", "analyze", "bag_metrics", "extract_bag",
           "write_report"]
