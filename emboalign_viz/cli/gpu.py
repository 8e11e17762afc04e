"""`emboalign-viz gpu-check`: each real model backend on a GPU, with its throughput.

Its options are `emboalign_viz.bench.gpu`'s own, so `main` hands it the raw arguments before
argparse would read them (and answer --help itself).
"""

from __future__ import annotations

from emboalign_viz.bench.gpu import main as gpu_main


def cmd_gpu_check(argv: list[str]) -> int:
    """Run the GPU check with the arguments after `gpu-check`."""
    return gpu_main(argv)
