"""The scene setup's actions, apart from the GUI: what adds the masks, keypoints, program, rollouts and
rollout depth that an imported scene lacks (`pipeline.graph.needs.requirements` says which).

`SceneSetup` wraps the app's store. Each action checks what the page sent now (a bad value is a
message, never an exception), then queues the change on the store's worker (`AppState.submit_edit`),
where it becomes a new version of that stage's output and the stages downstream go stale. What a
queued job did, or why it failed, is passed to `report` and kept in `last_message`.

Masks come from SAM / SAM2 when weights are configured (`--sam-checkpoint`, else the environment
variable `EMBOALIGN_SAM_CHECKPOINT`), else from OpenCV GrabCut on the RGB-D (no model). Paths come
only from under the allowed roots (`emboalign_viz.app.data_roots`). Rollout videos and depth folders are
kept in the session as the import keeps them (`import/rollouts.json`); backends chosen by name go to
the manifest's backends; both are read back when the session is reopened. The VLM's key is read from
the environment when it is called and never stored.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emboalign_viz.app.data_roots import DataRoots
from emboalign_viz.app.program_edits import store_program
from emboalign_viz.app.restore import ROLLOUTS_JSON
from emboalign_viz.app.setup_edits import (
    check_name,
    delete_mask,
    put_mask,
    rename_mask,
    template_program,
    with_grasp_keypoint,
)
from pipeline.constraints.rekep import import_rekep
from pipeline.core.context import StageContext
from pipeline.core.types import Observation
from pipeline.depth.files import FileDepth
from pipeline.graph.backends import BackendChoice, apply_choice, build_backend
from pipeline.observation.grabcut import GrabCutSegmenter
from pipeline.observation.prompts import MaskPrompt, validate_prompt
from pipeline.rollouts.folder import FolderVideos

SAM_ENV = "EMBOALIGN_SAM_CHECKPOINT"
MASKS_JSON = "import/setup_masks.json"  # how each mask was made (prompt, segmenter)
LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclass(frozen=True)
class SetupOptions:
    """What the app was started with for the scene setup.

    data_roots: the `--data-root` folders (the session store is always allowed too).
    sam_checkpoint / sam_from: SAM weights and which option or variable gave them (None: GrabCut).
    allow_commands: whether the page may choose `command:` backends (which run programs on the
        server); the app allows it only when bound to loopback.
    sam_model: an already built SAM model (tests).
    """

    data_roots: tuple[str, ...] = ()
    sam_checkpoint: str | None = None
    sam_from: str = ""
    allow_commands: bool = True
    sam_model: Any = field(default=None, repr=False, compare=False)

    @staticmethod
    def build(data_roots: Sequence[str | os.PathLike] = (), sam_checkpoint: str | None = None, *,
              host: str = "127.0.0.1", environ: Mapping[str, str] | None = None) -> SetupOptions:
        """Options from the command line, with the SAM checkpoint from the environment when not given."""
        env = os.environ if environ is None else environ
        ckpt, source = (sam_checkpoint, "--sam-checkpoint") if sam_checkpoint else (env.get(SAM_ENV) or None, SAM_ENV)
        return SetupOptions(tuple(str(p) for p in data_roots), ckpt, source if ckpt else "",
                            allow_commands=host in LOOPBACK)

    def segmenter_label(self) -> str:
        """Which segmenter the masks come from, in words."""
        if self.sam_checkpoint or self.sam_model is not None:
            return f"SAM / SAM2 (`{self.sam_checkpoint or 'given model'}`, from {self.sam_from or 'the app'})"
        return (f"GrabCut (OpenCV, no model; give --sam-checkpoint or set {SAM_ENV} for SAM)")


# ---- the actions on the store -----------------------------------------------------------------------


class SceneSetup:
    """The setup actions on one app store (see the module docstring).

    Args:
        state: the app's `AppState`.
        options: `SetupOptions` (roots, SAM, commands).
        report: called with what a queued action did or why it failed (from the worker thread).
    """

    def __init__(self, state, options: SetupOptions | None = None, report: Callable[[str], None] | None = None):
        self.state = state
        self.options = options or SetupOptions()
        self.report = report
        self.last_message = ""
        self._sam = None

    @property
    def roots(self) -> DataRoots:
        """The allowed roots: the session store, then every --data-root."""
        session = self.state.session
        store = [session.path.parent] if session is not None else []
        return DataRoots.of(store + list(self.options.data_roots))

    def _say(self, text: str) -> tuple[bool, str]:
        self.last_message = text
        if self.report is not None:
            self.report(text)
        return False, text

    def _queue(self, label: str, job: Callable[[Any], str]) -> tuple[bool, str]:
        """Run `job(trial) -> message` on the worker; any exception it raises becomes the message."""
        def run() -> None:
            try:
                msg = job(self.state.trial)
            except Exception as e:  # every failure is a message in the panel, never a dead worker
                msg = f"{label} failed: {e}"
            self.last_message = msg
            if self.report is not None:
                self.report(msg)

        ok, msg = self.state.submit_edit(label, run)
        if not ok:
            return self._say(msg)
        self.last_message = msg
        return True, msg

    def _observation(self) -> Observation:
        trial = self.state.trial
        obs = trial.outputs.get("observation")
        if trial.world is not None or obs is None:
            raise ValueError("scene setup edits an imported scene; this session's observation comes from the "
                             "embedded tabletop" if trial.world is not None else "the observation is not loaded")
        return obs

    # ---- masks ----------------------------------------------------------------------------------

    @property
    def segmenter_name(self) -> str:
        """"sam" when SAM weights are configured, else "grabcut"."""
        return "sam" if (self.options.sam_checkpoint or self.options.sam_model is not None) else "grabcut"

    def _segment(self, obs: Observation, prompt: MaskPrompt) -> tuple[np.ndarray, str]:
        if self.segmenter_name == "grabcut":
            seg = GrabCutSegmenter().segment(obs.rgb, [prompt], depth=obs.depth)
        else:
            if self._sam is None:
                from pipeline.observation.sam import (  # heavy: torch, transformers
                    SamSegmenter,
                    SegmentationConfig,
                )

                cfg = SegmentationConfig(**({"checkpoint": self.options.sam_checkpoint}
                                            if self.options.sam_checkpoint else {}))
                self._sam = SamSegmenter(cfg, model=self.options.sam_model)
            seg = self._sam.segment(obs.rgb, [prompt])
        return seg.masks[0], seg.backend

    def segment(self, name: str, box: Sequence[float] | None = None, points: Sequence[Sequence[float]] = (),
                labels: Sequence[int] = (), replace_id: int | None = None) -> tuple[bool, str]:
        """Segment one object from a box (u0, v0, u1, v1) and / or points (1 foreground, 0 background) as a
        new mask, or as mask `replace_id` again; a new observation version."""
        try:
            obs = self._observation()
            if replace_id is not None and replace_id not in obs.instance_names:
                raise ValueError(f"no mask {replace_id} to segment again")
            name = check_name(name, obs, except_id=replace_id)
            b = None
            if box is not None:
                if len(box) != 4:
                    raise ValueError(f"box: expected u0, v0, u1, v1, got {len(box)} numbers")
                (u0, u1), (v0, v1) = sorted(map(float, box[0::2])), sorted(map(float, box[1::2]))
                b = (u0, v0, u1, v1)  # two corners in any order
            prompt = MaskPrompt(name=name, box=b, points=tuple((float(u), float(v)) for u, v in points),
                                labels=tuple(int(x) for x in labels))
            validate_prompt(prompt, *obs.rgb.shape[:2])
        except (ValueError, TypeError) as e:
            return self._say(str(e))

        def job(trial) -> str:
            cur = trial.outputs["observation"]
            mask, backend = self._segment(cur, prompt)
            new = put_mask(cur, mask, name, backend, replace_id)
            what = "segmented again" if replace_id is not None else "added"
            iid = next(k for k, v in new.instance_names.items() if v == name)
            trial.set_observation(new, note=f"mask {iid} {name} {what} by {backend}")
            self._save_prompt(new, iid, prompt, backend)
            return f"mask {iid} **{name}** {what} by {backend} ({int((new.instance_masks == iid).sum())} px)"

        return self._queue(f"mask {name}", job)

    def _save_prompt(self, obs: Observation, iid: int, prompt: MaskPrompt, backend: str) -> None:
        session = self.state.session
        if session is None:
            return
        old = session.load_json(MASKS_JSON) if (session.path / MASKS_JSON).is_file() else {"masks": []}
        old["masks"].append({"id": iid, "name": prompt.name, "box": prompt.box, "points": prompt.points,
                             "labels": prompt.labels, "backend": backend, "time": time.time()})
        session.save_json(MASKS_JSON, old)

    def delete(self, iid: int) -> tuple[bool, str]:
        """Delete mask `iid`; a new observation version (ids renumbered 1..n)."""
        try:
            delete_mask(self._observation(), int(iid))
        except (ValueError, TypeError) as e:
            return self._say(str(e))

        def job(trial) -> str:
            name = trial.outputs["observation"].instance_names.get(int(iid), "?")
            new = delete_mask(trial.outputs["observation"], int(iid))
            trial.set_observation(new, note=f"mask {iid} {name} deleted")
            return f"mask {iid} **{name}** deleted"

        return self._queue(f"delete mask {iid}", job)

    def rename(self, iid: int, name: str) -> tuple[bool, str]:
        """Name mask `iid`; a new observation version."""
        try:
            rename_mask(self._observation(), int(iid), name)
        except (ValueError, TypeError) as e:
            return self._say(str(e))

        def job(trial) -> str:
            new = rename_mask(trial.outputs["observation"], int(iid), name)
            trial.set_observation(new, note=f"mask {iid} named {new.instance_names[int(iid)]}")
            return f"mask {iid} is now **{new.instance_names[int(iid)]}**"

        return self._queue(f"rename mask {iid}", job)

    # ---- keypoints and the program ---------------------------------------------------------------

    def propose_keypoints(self) -> tuple[bool, str]:
        """Keypoints proposed from the current masks; a new keypoints version."""
        try:
            if not self._observation().instance_names:
                raise ValueError("no masks yet: add a mask first")
        except ValueError as e:
            return self._say(str(e))

        def job(trial) -> str:
            kp = trial.propose_keypoints()
            return f"keypoints version **{kp.version}**: {kp.count} proposed from the masks"

        return self._queue("propose keypoints", job)

    def template(self, grasp: int = 0) -> tuple[bool, str]:
        """(True, a template program over the current keypoints) or (False, why there is none)."""
        try:
            return True, template_program(self._observation(), self.state.output("keypoints"), grasp)
        except ValueError as e:
            return self._say(str(e))

    def set_grasp_keypoint(self, index: int) -> tuple[bool, str]:
        """Mark keypoint `index` as the grasp keypoint: the program's `grasp_keypoint` line; a new version."""
        kp, prog = self.state.output("keypoints"), self.state.trial.program
        if kp is None or not 0 <= int(index) < kp.count:
            return self._say(f"grasp keypoint {index}: expected one of the {0 if kp is None else kp.count} keypoints")
        if prog is None:
            return self._say("no program yet: start from the template (it names the grasp keypoint) and Apply it")
        disabled = frozenset(c.name for c in prog.constraints if not c.enabled)

        def job(trial) -> str:
            p = store_program(trial, with_grasp_keypoint(trial.program.source, int(index)), disabled)
            return f"program version **{p.version}**: grasp keypoint {index} ({kp.object_names[int(index)]})"

        return self._queue(f"grasp keypoint {index}", job)

    def load_rekep(self, path: str) -> tuple[bool, str]:
        """A ReKep query folder (under the allowed roots) as a new program version."""
        try:
            folder = self.roots.check(path, "ReKep folder")
            source, meta = import_rekep(folder)
        except (ValueError, OSError) as e:
            return self._say(str(e))

        def job(trial) -> str:
            p = trial.set_program(source, origin="import", backend=f"rekep:{folder.name}", metadata=meta)
            return f"program version **{p.version}** from ReKep folder `{folder}` ({len(p.constraints)} constraints)"

        return self._queue("load ReKep folder", job)

    def ask_vlm(self, base_url: str, model: str) -> tuple[bool, str]:
        """The VLM at `base_url` writes a program over the keypoints (key from the environment only)."""
        from pipeline.constraints.openai import (  # heavy: only when asked
            OpenAIChatConfig,
            OpenAIChatVLM,
        )

        if self.state.output("keypoints") is None:
            return self._say("no keypoints yet: propose them first (the VLM sees them numbered)")
        try:
            config = OpenAIChatConfig.from_env(base_url=base_url.strip() or None, model=model.strip() or None)
        except ValueError as e:
            return self._say(str(e))

        def job(trial) -> str:
            vlm = OpenAIChatVLM(config, sandbox=trial.sandbox)
            try:
                answer = vlm.write(trial.outputs["observation"], trial.outputs["keypoints"], StageContext())
            except Exception as e:
                raise RuntimeError(_redact(str(e), config.api_key)) from None
            p = trial.set_program(answer.source, origin="vlm", backend=vlm.name, metadata=answer.metadata)
            return f"program version **{p.version}** written by {config.model} at {config.base_url}"

        return self._queue(f"ask {config.model}", job)

    # ---- rollouts and their depth ------------------------------------------------------------------

    def load_rollouts(self, path: str) -> tuple[bool, str]:
        """A folder of rollout videos (under the allowed roots): the rollouts stage runs on it now."""
        try:
            folder = self.roots.check(path, "rollout videos")
            videos = FolderVideos(folder)
            probes = videos.probe()
            self._observation()
        except (ValueError, OSError) as e:
            return self._say(str(e))

        def job(trial) -> str:
            trial.new_source("rollouts")  # other files: a new version, and what follows goes stale
            trial.backends.video = videos
            if trial.config.n_rollouts != len(probes):
                trial.set_config(n_rollouts=len(probes))
                if self.state.session is not None:
                    self.state.session.set_config(trial.config)
            depth = trial.backends.depth
            if isinstance(depth, FileDepth):
                depth.order = _depth_order(depth.folder, [Path(p["file"]).stem for p in probes])
            rec = trial.run_stage("rollouts", StageContext())
            if rec.state != "done":
                return f"rollouts {rec.state}: {rec.error or rec.note}"
            self._save_rollouts(videos, depth if isinstance(depth, FileDepth) else None)
            return f"rollouts version **{rec.version}**: {len(probes)} videos from `{folder}`"

        return self._queue("load rollouts", job)

    def load_rollout_depth(self, path: str) -> tuple[bool, str]:
        """A folder of depth files for the rollouts (under the allowed roots): the depth backend."""
        try:
            folder = self.roots.check(path, "rollout depth")
            video = self.state.trial.backends.video
            stems = ([Path(p["file"]).stem for p in video.probe()] if isinstance(video, FolderVideos) else None)
            depth = FileDepth(folder, order=_depth_order(folder, stems))
            n = len(stems) if stems else len(depth.entries())
            for i in range(n):
                depth.entry(i)
        except (ValueError, OSError) as e:
            return self._say(str(e))

        def job(trial) -> str:
            trial.new_source("depth")
            trial.backends.depth = depth
            if isinstance(trial.backends.video, FolderVideos) and self._has_rollouts_json():
                self._save_rollouts(None, depth)
            else:
                self._save_choice("depth", f"files:{folder}")
            return f"rollout depth from `{folder}` ({n} entries); depth and what follows run again"

        return self._queue("load rollout depth", job)

    def choose_backend(self, stage: str, value: str) -> tuple[bool, str]:
        """A video ("command:TEMPLATE") or depth ("depth-anything[:CKPT]", "command:...", "files:DIR")
        backend by name; built once now (cheap: weights load on first use), so a bad value is a message."""
        value = str(value).strip()
        kinds = {"video": ("command",), "depth": ("depth-anything", "command", "files")}
        if stage not in kinds:
            return self._say(f"backend for {stage!r}: only video and depth are chosen here")
        try:
            kind, _, arg = value.partition(":")
            if kind not in kinds[stage]:
                raise ValueError(f"{stage} backend {value!r}: expected one of "
                                 + ", ".join(f"{k}:..." for k in kinds[stage])
                                 + (" (a folder of videos: Load videos)" if stage == "video" else ""))
            if kind == "command" and not self.options.allow_commands:
                raise ValueError("command backends run programs on the server: the page may choose them only "
                                 "when the app is bound to loopback")
            if kind == "files":
                value = f"files:{self.roots.check(arg, 'depth files')}"
            choice = BackendChoice(**{stage: value}).validate()
            build_backend(stage, value, choice.device, self.state.trial.config)
            self._observation()
        except (ValueError, TypeError, OSError) as e:
            return self._say(str(e))

        def job(trial) -> str:
            apply_choice(trial, choice)  # as a reopened session builds it (its name is the choice)
            self._save_choice(stage, value)
            return f"{stage} backend **{value}**: {'Next step runs it' if stage == 'video' else 'depth runs again'}"

        return self._queue(f"{stage} backend", job)

    # ---- persistence ---------------------------------------------------------------------------------

    def _has_rollouts_json(self) -> bool:
        s = self.state.session
        return s is not None and (s.path / ROLLOUTS_JSON).is_file()

    def _save_rollouts(self, videos: FolderVideos | None, depth: FileDepth | None) -> None:
        """`import/rollouts.json` as the import writes it (resampling + depth folder and order)."""
        s = self.state.session
        if s is None:
            return
        data = dict(videos.last_resampling) if videos is not None else s.load_json(ROLLOUTS_JSON)
        data["depth_folder"] = None if depth is None else str(depth.folder.resolve())
        data["depth_order"] = None if depth is None else depth.order
        data["set_up_in_app"] = True  # an added key: the import's readers ignore it
        s.save_json(ROLLOUTS_JSON, data)

    def _save_choice(self, stage: str, value: str) -> None:
        """The manifest's backend of `stage` (what a reopened session builds); a stored rollouts.json that
        would override it is set aside (video) or loses its depth folder (depth)."""
        s = self.state.session
        if s is None:
            return
        current = BackendChoice.from_dict(s.backends).to_dict()
        current[stage] = value
        s.set_backends(current)
        if value != "embedded" and self._has_rollouts_json():
            data = s.load_json(ROLLOUTS_JSON)
            if stage == "video":
                (s.path / ROLLOUTS_JSON).rename(s.path / f"import/rollouts-superseded-{int(time.time())}.json")
            elif data.get("depth_folder"):
                data["depth_folder"], data["depth_order"] = None, None
                s.save_json(ROLLOUTS_JSON, data)


def _depth_order(folder: Path, stems: list[str] | None) -> list[str] | None:
    """Depth entries matched to the videos by name when every video has one, else None (natural order)."""
    if not stems or not Path(folder).is_dir():
        return None
    names = {p.stem for p in Path(folder).iterdir()} | {p.name for p in Path(folder).iterdir()}
    return list(stems) if all(s in names for s in stems) else None


def _redact(text: str, key: str | None) -> str:
    return text.replace(key, "***") if key else text
