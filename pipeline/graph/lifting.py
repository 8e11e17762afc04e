"""Tracking and lifting on demand: one rollout at a time, in the order selection asks for them.

Eq. 5's point is to lift as few rollouts as needed, so the tracking and depth stages start with the
most plausible rollout (every rollout with `lift_all`) and selection lifts more as it goes. The
trial's "tracking" (`Tracks`) and "depth" (`Lifted`) outputs grow by one rollout each time; these
functions read and extend them in the trial's `outputs`. Imported 3D tracks
(`pipeline.depth.imported.ImportedTracks3D`) are served as they are instead of being lifted.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Lifted, Track2D, Track3D, Tracks
from pipeline.depth import VideoDepth, lift_rollout
from pipeline.depth.imported import ImportedTracks3D
from pipeline.graph.records import StageRecord
from pipeline.tracking import Tracker, track_rollout


def rank_order(outputs: dict[str, Any]) -> list[int]:
    """Rollouts by s_vis (most plausible first); by index when plausibility has not run."""
    if outputs.get("plausibility") is None:
        return list(range(outputs["rollouts"].count))
    s = outputs["plausibility"].plausibility.s_vis
    return [int(i) for i in np.argsort(s, kind="stable")]


def ensure_tracked(outputs: dict[str, Any], tracker: Tracker, i: int, ctx: StageContext) -> Track2D:
    """Rollout i's 2D tracks: the stored ones, else tracked now and added to outputs["tracking"]."""
    tracks: Tracks = outputs["tracking"]
    if tracks.get(i) is None:
        tr = track_rollout(tracker, outputs["rollouts"].rollouts[i], outputs["keypoints"], outputs["observation"], ctx)
        outputs["tracking"] = Tracks(tracks=tracks.tracks + (tr,))
    return outputs["tracking"].get(i)


def ensure_lifted(outputs: dict[str, Any], tracker: Tracker, depth: VideoDepth, i: int, ctx: StageContext) -> Track3D:
    """Rollout i's lifted tracks: the stored ones, else tracked (if needed) and lifted now, added to
    outputs["depth"]."""
    lifted: Lifted = outputs["depth"]
    got = lifted.get(i)
    if got is not None:
        return got
    tr2 = ensure_tracked(outputs, tracker, i, ctx.sub(0, 0.5))
    if isinstance(depth, ImportedTracks3D):  # 3D tracks a pipeline lifted elsewhere: no depth to fit
        tr3 = depth.track3d(i, outputs["observation"])
    else:
        tr3 = lift_rollout(depth, outputs["rollouts"].rollouts[i], tr2, outputs["observation"],
                           outputs["keypoints"], ctx.sub(0.5, 0.8))
    outputs["depth"] = Lifted(tracks=lifted.tracks + (tr3,))
    ctx.progress(1.0, f"lifted rollout {i}")
    return tr3


def note_on_demand(records: dict[str, StageRecord], stage: str, lifted: list[int]) -> None:
    """Add to `stage`'s record that selection made it track or lift these rollouts too."""
    rec = records.get(stage)
    if rec is not None:
        note = f"{rec.note}; +{len(lifted)} on demand for selection ({', '.join(map(str, lifted))})"
        records[stage] = replace(rec, note=note)
