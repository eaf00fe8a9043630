"""``dfls-sweep``: campaigns of offline closed loops (``dfls-sim``) on Dask distributed.

One idea per module: :mod:`~dfls_ros.sweep.spec` (spec + flags -> runs),
:mod:`~dfls_ros.sweep.keys` (run keys, content hashes, the runs' AMPC settings),
:mod:`~dfls_ros.sweep.graph` (runs through the ROS graph in sim time),
:mod:`~dfls_ros.sweep.worker` (one run / one batch in a worker, per-worker cache),
:mod:`~dfls_ros.sweep.store` (Parquet part files, atomic, deduplicated on read),
:mod:`~dfls_ros.sweep.engine` (Dask client, batching, progress, failures),
:mod:`~dfls_ros.sweep.report` (box plots, heat map, worst runs), :mod:`~dfls_ros.sweep.cli`.
"""
