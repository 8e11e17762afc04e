"""Panels of the viser app: each owns one GUI folder or scene subtree and redraws from the store."""

from emboalign_viz.app.panels.client_scene import ClientScene
from emboalign_viz.app.panels.rollouts import RolloutsPanel
from emboalign_viz.app.panels.scene import SharedScene, TimeControls
from emboalign_viz.app.panels.stages import StageBar

__all__ = ["ClientScene", "RolloutsPanel", "SharedScene", "StageBar", "TimeControls"]
