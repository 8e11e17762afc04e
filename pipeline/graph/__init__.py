"""The stage graph: one scene through the stages, with reuse, staleness, versions and backends by name.

- `trial.py`: `Trial`, the EmboAlign stages wired to the stage packages' functions.
- `engine.py`: `StageGraph`, running stages in order, reusing unchanged ones, skipping after failures.
- `records.py`: `StageRecord`, `STATES`, `UPSTREAM` and the fingerprints (what decides reuse).
- `lifting.py`: tracking and lifting on demand, one rollout at a time, in the order selection asks.
- `backends.py`: `BackendChoice` (the `--plausibility/--tracker/...` flags), `Backends`, `apply_choice`.
- `ablation.py`: the paper's component ablation (`VARIANTS`, `run_variants`) sharing one trial's work.
"""

from pipeline.graph.ablation import VARIANTS, run_variants
from pipeline.graph.backends import BackendChoice, Backends, Lazy, apply_choice
from pipeline.graph.engine import NoRolloutAccepted
from pipeline.graph.records import STATES, UPSTREAM, StageRecord, fingerprint_of
from pipeline.graph.trial import Trial

__all__ = [
    "STATES",
    "UPSTREAM",
    "VARIANTS",
    "BackendChoice",
    "Backends",
    "Lazy",
    "NoRolloutAccepted",
    "StageRecord",
    "Trial",
    "apply_choice",
    "fingerprint_of",
    "run_variants",
]
