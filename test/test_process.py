"""freeze_startup_heap: start-up objects leave the collector's view, new ones do not."""

from __future__ import annotations

import gc

from dfls_ros.process import freeze_startup_heap


def test_freeze_moves_startup_objects_out_of_collection() -> None:
    startup_state = [object() for _ in range(1000)]
    try:
        freeze_startup_heap()
        assert gc.get_freeze_count() >= len(startup_state)
        frozen = gc.get_freeze_count()
        garbage = []
        garbage.append(garbage)  # a reference cycle made after start-up is still collected
        del garbage
        assert gc.collect() >= 1
        assert gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()
