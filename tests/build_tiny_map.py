"""Build the ``tiny`` test map once into a directory, for ``CREDLOC_TEST_TINY_MAP``.

python tests/build_tiny_map.py /tmp/tiny && CREDLOC_TEST_TINY_MAP=/tmp/tiny pytest ...
"""

from __future__ import annotations

import sys
from pathlib import Path

from app.pipeline.mapbuild import build_map
from app.pipeline.modelbuild import build_error_models
from app.sim.presets import simulate_bundle

if __name__ == "__main__":
    out = Path(sys.argv[1])
    simulate_bundle("tiny", out, seed=0, progress=False, workers=1)
    build_map(out, progress=False)
    build_error_models(out, self_check=False)
    print(out)
