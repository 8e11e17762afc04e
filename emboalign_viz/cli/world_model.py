"""`emboalign-viz world-model train`: train the embedded plausibility backend's latent world model.

Self-supervised on clean rollouts of the embedded world on training seeds (>= 10000, disjoint from the
evaluation seeds 0-199 of `bench` and the tests); writes the weights file and prints its sha256.
With the defaults it rebuilds the shipped weights byte for byte (`docs/world-model.md`).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from emboalign_viz.cli.bench import parse_seeds
from emboalign_viz.cli.common import UsageError, print_json
from emboalign_viz.progress import TerminalProgress
from pipeline.plausibility.latent_world import SHIPPED_SHA256, SHIPPED_WEIGHTS
from pipeline.plausibility.training import TRAIN_SEED_MIN, TrainConfig, train_world_model


def cmd_world_model(args) -> int:
    """Run `world-model train` with the parsed arguments; prints the file, its hash and the loss."""
    if args.world_model != "train":
        raise UsageError(f"world-model: unknown command {args.world_model!r}")
    config = TrainConfig()
    if args.seeds is not None:
        seeds = parse_seeds(args.seeds)
        bad = [s for s in seeds if s < TRAIN_SEED_MIN]
        if bad:
            raise UsageError(f"--seeds: {bad} are below {TRAIN_SEED_MIN}; seeds 0-199 are evaluation seeds "
                             f"(bench, tests) and never train the model; use seeds >= {TRAIN_SEED_MIN}")
        config = replace(config, world_seeds=seeds)
    if args.steps is not None:
        if args.steps < 1:
            raise UsageError(f"--steps: expected >= 1, got {args.steps}")
        config = replace(config, steps=args.steps)
    out = Path(args.out) if args.out else SHIPPED_WEIGHTS
    progress = TerminalProgress(quiet=args.json)
    progress.begin("world-model", prefix="")
    result = train_world_model(out, config, progress=progress)
    reproduced = result.sha256 == SHIPPED_SHA256
    line = (f"world model: {result.path} sha256 {result.sha256} ({result.seconds:.0f} s, render "
            f"{result.render_seconds:.0f} s, {config.steps} steps, loss {result.losses[0]:.4f} -> "
            f"{sum(result.losses[-20:]) / len(result.losses[-20:]):.4f})")
    progress.end(line + (" = the shipped weights" if reproduced else ""))
    if not reproduced and not args.json:
        sys.stderr.write(f"to score with it: LatentWorldConfig(weights='{result.path}', sha256='{result.sha256}')\n")
    if args.json:
        print_json({"path": str(result.path), "sha256": result.sha256, "seconds": round(result.seconds, 2),
                    "render_seconds": round(result.render_seconds, 2), "steps": config.steps,
                    "world_seeds": list(config.world_seeds), "first_loss": result.losses[0],
                    "final_loss": sum(result.losses[-20:]) / len(result.losses[-20:]),
                    "shipped": reproduced})
    return 0
