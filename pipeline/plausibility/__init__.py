"""The plausibility stage (paper Eq. 3): s_vis, the cosine discrepancy between predicted and observed latents.

- `eq3.py`: the `PlausibilityBackend` Protocol and what every backend shares (anchors, discrepancy).
- `stage.py`: the stage function `score_rollouts` (s_vis, then the diagnostics of each rollout).
- `embedded.py`: `EmbeddedPlausibility` (`EmbeddedPlausibilityConfig`), fixed random features and a
  linear predictor in place of V-JEPA-2's networks.
- `vjepa2.py`: `VJEPA2Plausibility`, the paper's encoder and predictor (transformers).
- `diagnostics.py`: first-frame consistency and camera motion (`DiagnosticsConfig`), beyond the paper.

`BACKENDS` maps each `--plausibility` name to where its class lives ("module:Class"); importing this
package loads no model.
"""

from pipeline.plausibility.diagnostics import DiagnosticsConfig, diagnose
from pipeline.plausibility.embedded import EmbeddedPlausibility, EmbeddedPlausibilityConfig
from pipeline.plausibility.eq3 import PlausibilityBackend
from pipeline.plausibility.stage import score_rollouts

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.plausibility.embedded:EmbeddedPlausibility",
    "vjepa2": "pipeline.plausibility.vjepa2:VJEPA2Plausibility",
}

__all__ = [
    "BACKENDS",
    "DiagnosticsConfig",
    "EmbeddedPlausibility",
    "EmbeddedPlausibilityConfig",
    "PlausibilityBackend",
    "diagnose",
    "score_rollouts",
]
