"""The observation stage: the RGB-D image, camera, instance masks and instruction a trial starts from.

- `base.py`: the `SceneSource` Protocol and the stage function `observe_scene(source, ctx)`.
- `embedded.py`: `TabletopCamera` (`TabletopConfig`), the simulated tabletop's camera (the embedded backend).
- `files.py`: `load_scene` reads a real RGB-D scene from files (`SceneImportError` says what is wrong);
  `ImportedScene` hands it to the trial.
- `prompts.py`: `MaskPrompt` (a box and / or points per object) and `Segmentation`, with no model.
- `sam.py`: instance masks for a real image from SAM / SAM2 (transformers), used by the import.
- `grabcut.py`: instance masks with no model (OpenCV GrabCut on the RGB, kept off the supporting surface
  by the depth), the same prompts and result.

`BACKENDS` maps each source's name to where its class lives ("module:Class"), so that importing this
package loads no model.
"""

from pipeline.observation.base import SceneSource, observe_scene
from pipeline.observation.embedded import TabletopCamera, TabletopConfig
from pipeline.observation.files import ImportedScene, SceneFiles, SceneImportError, load_scene

BACKENDS: dict[str, str] = {
    "embedded": "pipeline.observation.embedded:TabletopCamera",
    "files": "pipeline.observation.files:ImportedScene",
}

__all__ = [
    "BACKENDS",
    "ImportedScene",
    "SceneFiles",
    "SceneImportError",
    "SceneSource",
    "TabletopCamera",
    "TabletopConfig",
    "load_scene",
    "observe_scene",
]
