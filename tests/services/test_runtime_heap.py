"""The served map is kept out of the cyclic garbage collector's full passes
(``runtime.settle_heap``), and a version swapped out is still collected."""

from __future__ import annotations

import gc
import weakref
from pathlib import Path

from app.services.runtime import MapRuntime, settle_heap


def test_the_served_map_is_frozen_and_a_swapped_out_version_is_collected(
    sim_tiny_map: Path,
) -> None:
    runtime = MapRuntime.load(sim_tiny_map)
    try:
        settle_heap()
        assert gc.get_freeze_count() > 0
        # frozen: in no generation a full collection traverses
        assert all(o is not runtime for o in gc.get_objects(generation=2))
        old = runtime.locate
        old.__dict__["self_cycle"] = old  # garbage only the cyclic collector frees
        gone = weakref.ref(old)
        del old
        runtime.reload_error_models()  # unfreezes, collects, freezes the new version
        assert gone() is None
        assert all(o is not runtime.locate for o in gc.get_objects(generation=2))
    finally:
        runtime.close()
