"""The plausibility stage (paper Eq. 3): s_vis, the cosine discrepancy between predicted and observed latents.

- `eq3.py`: the `PlausibilityBackend` Protocol and what every backend shares (anchors, discrepancy).
- `stage.py`: the stage function `score_rollouts` (s_vis, then the diagnostics of each rollout).
- `latent_world.py`: `LatentWorldModel` (`LatentWorldConfig`), the embedded backend: a small learned
  encoder, its EMA target and a latent predictor (`world_model.py`), trained self-supervised on clean
  rollouts (`training.py`); the weights ship in `weights/` (`docs/world-model.md`).
- `embedded.py`: `EmbeddedPlausibility` (`EmbeddedPlausibilityConfig`), the former stand-in: fixed random
  features and a linear predictor (no longer a `--plausibility` name; kept for comparison).
- `vjepa2.py`: `VJEPA2Plausibility`, the paper's encoder and predictor (transformers).
- `diagnostics.py`: first-frame consistency and camera motion (`DiagnosticsConfig`), beyond the paper.

`BACKENDS` maps each `--plausibility` name to where its class lives ("module:Class"); importing this
package loads no model.
"""

from pipeline.plausibility.diagnostics import DiagnosticsConfig, diagnose
from pipeline.plausibility.embedded import EmbeddedPlausibility, EmbeddedPlausibilityConfig
from pipeline.plausibility.eq3 import PlausibilityBackend
from pipeline.plausibility.latent_world import LatentWorldConfig, LatentWorldModel, WeightsError
from pipeline.plausibility.stage import score_rollouts

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.plausibility.latent_world:LatentWorldModel",
    "vjepa2": "pipeline.plausibility.vjepa2:VJEPA2Plausibility",
}

__all__ = [
    "BACKENDS",
    "DiagnosticsConfig",
    "EmbeddedPlausibility",
    "EmbeddedPlausibilityConfig",
    "LatentWorldConfig",
    "LatentWorldModel",
    "PlausibilityBackend",
    "WeightsError",
    "diagnose",
    "score_rollouts",
]
