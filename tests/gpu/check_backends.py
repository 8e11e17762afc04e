"""GPU check of every real model backend (a script, not a test: pytest does not collect it).

    python tests/gpu/check_backends.py               # on a GPU host: throughput of each backend
    python tests/gpu/check_backends.py --cpu-smoke   # tiny models on CPU: the code paths only

The same as `emboalign-viz gpu-check`; see `emboalign_viz/bench/gpu.py` and docs/models.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from emboalign_viz.bench.gpu import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
