"""The stage graph of EmboAlign: one scene through every stage, run next, run all, re-run after an edit.

A `Trial` holds one scene and the latest output of every stage; how stages are run, reused and made
stale is `engine.py`, what their fingerprints hash is `records.py`. Every stage's work is a function
of its stage package; the trial picks the backends (the embedded ones by default), keeps the edited
versions of keypoints and programs, and says what each stage did in its record's note. Tracking and
depth-and-lifting work per rollout, on demand, in the order selection asks for them (`lifting.py`);
`lift_all` lifts every rollout.

The graph never saves or draws anything itself: `on_record(record, output)` is called after every
stage so that the tool can store and log it.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Callable

import numpy as np

from pipeline.constraints import (
    ConstraintWriter,
    RecordedProgramWriter,
    Sandbox,
    spatial_cost,
    write_program,
)
from pipeline.constraints import scope_mask as program_scope_mask
from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import (
    STAGES,
    ConstraintProgram,
    Execution,
    Grasp,
    Keypoints,
    Lifted,
    Observation,
    OptimizeResult,
    RolloutCost,
    RolloutSet,
    SelectionResult,
    Track3D,
    Tracks,
    Trajectory,
)
from pipeline.execute import TabletopExecutor
from pipeline.graph.backends import Backends, embedded_backends
from pipeline.graph.edits import SceneEdits, program_failure_sentence
from pipeline.graph.engine import NeedsInput, NoRolloutAccepted, StageGraph
from pipeline.graph.lifting import (
    ensure_lifted,
    ensure_tracked,
    note_on_demand,
    rank_order,
)
from pipeline.graph.needs import missing_input
from pipeline.graph.records import GraphInputs, StageRecord, fingerprint_of
from pipeline.grasp import grasp_program_object
from pipeline.keypoints import KeypointConfig, propose_keypoints
from pipeline.observation import (
    ImportedScene,
    TabletopCamera,
    TabletopConfig,
    observe_scene,
)
from pipeline.optimize import optimize
from pipeline.plausibility import score_rollouts
from pipeline.retarget import describe_fit, retarget
from pipeline.rollouts import EmbeddedVideoModel, VideoGenerator, propose_rollouts
from pipeline.selection import grasped_mask, rollout_costs, select
from pipeline.sim import rendered_depth


class Trial(SceneEdits, StageGraph):
    """One scene through the pipeline, stage by stage.

    Args:
        config: the trial's parameters.
        world: the embedded tabletop's world spec (None for an imported scene).
        observation: an imported observation (None on the embedded tabletop).
        backends: stage backends; the embedded ones by default.
        sandbox: a `pipeline.constraints.Sandbox`; one is started on first use if None.
        on_record: called with (StageRecord, output) after every stage.
    """

    def __init__(
        self,
        config: PipelineConfig,
        *,
        world: Any = None,
        observation: Observation | None = None,
        backends: Backends | None = None,
        sandbox: Any = None,
        on_record: Callable[[StageRecord, Any], None] | None = None,
    ) -> None:
        config.validate()
        super().__init__(on_record)
        self.config = config
        self.world = world
        self.sim_private: Any = None  # the embedded video model's ground truth of the current rollouts
        self._imported_observation = observation
        self.backends = backends or embedded_backends(config, self._rendered_depth)
        self._sandbox = sandbox
        self._own_sandbox = sandbox is None
        self.programs: list[ConstraintProgram] = []  # every version, oldest first
        self._edited_source: str | None = None
        self._vlm_meta: dict[str, Any] = {}
        self._cost_cache: dict[tuple[str, int], Any] = {}
        self._keypoint_versions: list[Keypoints] = []  # every edited version, oldest first
        self._depth_cache: dict[int, np.ndarray] = {}
        self._observation_edit = 1  # > 1 once an imported observation was edited (`set_observation`)
        self._source_edit = {"rollouts": 1, "depth": 1}  # > 1 once their files were replaced (`new_source`)
        # An imported scene without a camera-to-base calibration (world = camera frame): the tool sets it
        # from the session's manifest; execute then says the calibration is missing.
        self.camera_framed = False
        # Imported scenes: None plans only; True (or the DispatchConfig to stream under) also streams the plan
        # to a simulated controller (`pipeline.execute.plan_only`); the tool sets it.
        self.robot_sim: Any = None

    # ------------------------------------------------------------------ public API

    @property
    def sandbox(self) -> Sandbox:
        """The constraint sandbox (started on first use when none was given)."""
        if self._sandbox is None:
            self._sandbox = Sandbox()
        return self._sandbox

    def close(self) -> None:
        """Stop the sandbox if this trial started it."""
        if self._own_sandbox and self._sandbox is not None:
            self._sandbox.close()
            self._sandbox = None

    def __enter__(self) -> "Trial":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_config(self, **changes: Any) -> list[str]:
        """Edit parameters (eps, lam, n_rollouts, seed, ...); returns the stages made stale."""
        opt_keys = {"lam", "w_rot", "ftol", "maxiter"}
        opt_changes = {k: v for k, v in changes.items() if k in opt_keys}
        other = {k: v for k, v in changes.items() if k not in opt_keys}
        cfg = replace(self.config, **other)
        if opt_changes:
            cfg = replace(cfg, optimize=replace(cfg.optimize, **opt_changes))
        cfg.validate()
        before = {s: self.state(s) for s in STAGES}
        self.config = cfg
        return [s for s in STAGES if before[s] in ("done", "reused") and self.state(s) == "stale"]

    def restore(self, stage: str, output: Any, *, backend: str, version: int, duration_s: float = 0.0,
                note: str = "", programs: list[ConstraintProgram] | None = None,
                params: dict[str, Any] | None = None) -> StageRecord:
        """Put back a stored stage output (reopening a session) so that it counts as done, not stale."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {', '.join(STAGES)}")
        self.outputs[stage] = output
        if stage == "observation" and self._imported_observation is not None:
            self._imported_observation = output
            self._observation_edit = int((params or {}).get("edit_version", 1))
        if stage in self._source_edit:
            self._source_edit[stage] = int((params or {}).get("source_edit", 1))
        if stage == "constraints":
            self.programs = list(programs or [output])
            if getattr(output, "origin", "vlm") != "vlm":
                self._edited_source = output.source
        self._versions[stage] = version
        rec = StageRecord(stage=stage, state="done", backend=backend, params=self.stage_params(stage),
                          fingerprint=self.fingerprint(stage), duration_s=duration_s, version=version, note=note)
        self.records[stage] = rec
        return rec

    @property
    def imported(self) -> bool:
        """Whether the scene was imported (a real capture), not the embedded tabletop's."""
        return self._imported_observation is not None

    @property
    def vlm_metadata(self) -> dict[str, Any]:
        """How the newest VLM-written program came about (prompt, raw answer, model, parse errors, ...)."""
        return dict(self._vlm_meta)

    @property
    def program(self) -> ConstraintProgram | None:
        """The current constraint program (None before the constraints stage)."""
        return self.outputs.get("constraints")

    def missing_input(self, stage: str) -> str | None:
        """What `stage` lacks, as a sentence (`pipeline.graph.needs`); only an imported scene can lack input."""
        if self._imported_observation is None:
            return None
        return missing_input(self, stage)

    def _executor_name(self) -> str:
        """Who runs the execute stage: the tabletop, else a simulated controller or the plan alone."""
        if self.world is not None:
            return TabletopExecutor.name
        return "simulated-controller" if self.robot_sim else "plan-only"

    def _inputs(self) -> GraphInputs:
        kp, prog = self.outputs.get("keypoints"), self.outputs.get("constraints")
        return GraphInputs(
            config=self.config, backends=tuple(sorted(self.backends.names.items())),
            keypoints_version=None if kp is None else kp.version,
            program_version=None if prog is None else prog.version, edited_source=self._edited_source,
            imported=self._imported_observation is not None, has_world=self.world is not None,
            observation_version=self._observation_edit, executor=self._executor_name(),
            source_edits=tuple(sorted(self._source_edit.items())),
        )

    # ------------------------------------------------------------------ the stages: (output, backend, note)

    def _stage_observation(self, ctx):
        c = self.config
        if self._imported_observation is not None:
            obs = observe_scene(ImportedScene(self._imported_observation), ctx)
            return obs, obs.backend, "imported"
        camera = TabletopCamera(TabletopConfig(task=c.task, seed=c.seed, width=c.width, height=c.height), self.world)
        self.world = camera.world
        obs = observe_scene(camera, ctx)
        return obs, obs.backend, f"task {c.task}, seed {c.seed}"

    def _stage_keypoints(self, ctx):
        kp = self.outputs.get("keypoints")
        if kp is not None and kp.version > 1:  # an edit stands until the user asks for a fresh proposal
            return kp, "user", f"version {kp.version} (edited), {kp.count} keypoints"
        kp = propose_keypoints(self.outputs["observation"], KeypointConfig(), ctx)
        if kp.count == 0:
            raise NeedsInput("The masks gave no keypoints (no mask has enough valid depth). Redraw the masks in "
                             "Scene setup, or place keypoints by clicking in the Keypoints tab.")
        return kp, kp.backend, f"{kp.count} keypoints, {len(kp.crowded)} crowded label pairs"

    def _stage_constraints(self, ctx):
        if self._edited_source is not None and self.program is not None:
            prog = self.program
            failure = program_failure_sentence(prog)
            if failure is not None:
                raise ValueError(failure)
            return prog, prog.backend, f"version {prog.version} ({prog.origin})"
        parent = self.programs[-1].version if self.programs else None
        prog, self._vlm_meta = write_program(self._writer(), self.outputs["observation"], self.outputs["keypoints"],
                                             ctx, version=(parent or 0) + 1, parent_version=parent)
        self.programs.append(prog)
        failure = program_failure_sentence(prog)
        if failure is not None:  # a VLM answer without a usable constraint: selection must not run on it
            self.outputs["constraints"] = prog
            raise ValueError(failure)
        failed = [c.name for c in prog.constraints if c.error]
        note = f"{len(prog.constraints)} constraints"
        if prog.program_error:
            note += f"; program error: {prog.program_error}"
        if failed:
            note += f"; failed to compile (excluded from costs): {', '.join(failed)}"
        return prog, prog.backend, note

    def _writer(self) -> ConstraintWriter:
        """The chosen VLM, else the embedded tabletop's recorded programs."""
        if self.backends.vlm is not None:
            return self.backends.vlm
        if self.world is None:
            raise RuntimeError("no constraint program: import one (--constraints) or connect a VLM backend")
        return RecordedProgramWriter(self.world)

    def _stage_rollouts(self, ctx):
        c = self.config
        video = self._video_model()
        rs = propose_rollouts(video, self.outputs["observation"], c.n_rollouts, c.n_frames, c.seed, ctx)
        self.sim_private = video.private if isinstance(video, EmbeddedVideoModel) else None
        self._depth_cache.clear()
        return rs, rs.backend, f"{rs.count} rollouts x {rs.rollouts[0].frames.shape[0] if rs.count else 0} frames"

    def _video_model(self) -> VideoGenerator:
        """The chosen video model, else the embedded tabletop's simulator."""
        if self.backends.video is not None:
            return self.backends.video
        if self.world is None:
            raise RuntimeError("rollouts: no video generator for an imported scene (import --rollouts DIR, "
                               "or pick a video backend)")
        return EmbeddedVideoModel(self.world)

    def _rendered_depth(self, i: int) -> np.ndarray:
        """Rollout i's rendered depth, the embedded depth backend's source (one rollout cached)."""
        if self.sim_private is None:
            raise RuntimeError("embedded depth: no simulator data for these rollouts")
        if i not in self._depth_cache:
            self._depth_cache = {i: rendered_depth(self.world, self.sim_private, i)}
        return self._depth_cache[i]

    def _stage_plausibility(self, ctx):
        rs: RolloutSet = self.outputs["rollouts"]
        scores = score_rollouts(rs, self.outputs["observation"], self.backends.plausibility, ctx)
        s_vis = scores.plausibility.s_vis
        return scores, scores.plausibility.backend, f"s_vis {np.min(s_vis):.4f}..{np.max(s_vis):.4f}"

    def _stage_tracking(self, ctx):
        self.outputs["tracking"] = Tracks(tracks=())
        order = rank_order(self.outputs)
        todo = order if self.config.lift_all else order[:1]
        for j, i in enumerate(todo):
            ensure_tracked(self.outputs, self.backends.tracker, i, ctx.sub(j / len(todo), (j + 1) / len(todo)))
        return self.outputs["tracking"], self.backends.tracker.name, f"tracked {len(todo)} rollout(s); more on demand"

    def _stage_depth(self, ctx):
        self.outputs["depth"] = Lifted(tracks=())
        todo = [t.rollout for t in self.outputs["tracking"].tracks]
        for j, i in enumerate(todo):
            self._lifted(i, ctx.sub(j / len(todo), (j + 1) / len(todo)))
        return self.outputs["depth"], self.backends.depth.name, f"lifted {len(todo)} rollout(s); more on demand"

    def _lifted(self, i: int, ctx: StageContext) -> Track3D:
        """Rollout i lifted (tracked and lifted now if it was not yet)."""
        return ensure_lifted(self.outputs, self.backends.tracker, self.backends.depth, i, ctx)

    def scope_mask(self) -> np.ndarray:
        """(T, C) bool: where each constraint of the current program counts; none where it failed to compile."""
        prog = self.program
        mask = program_scope_mask(prog, self.config.n_frames, mode=self.config.scope_mode)
        for j, c in enumerate(prog.constraints):
            if c.error:
                mask[:, j] = False
        return mask

    def costs_for(self, rollouts: list[int]) -> dict[int, RolloutCost]:
        """Eq. 4 for the given lifted rollouts under the current program (cached per version)."""
        key = fingerprint_of({"v": self.program.version, "mode": self.config.scope_mode})
        todo = [i for i in rollouts if (key, i) not in self._cost_cache]
        if todo:
            tracks = [self.outputs["depth"].get(i) for i in todo]
            costs = rollout_costs(self.sandbox, self.program, tracks,
                                  self.outputs["keypoints"].instance_ids, self.scope_mask(), spatial_cost)
            for i, c in zip(todo, costs):
                self._cost_cache[(key, i)] = c
        return {i: self._cost_cache[(key, i)] for i in rollouts}

    def _stage_selection(self, ctx):
        c = self.config
        # Everything already lifted is re-scored in one batch (fast after an edit).
        already = [t.rollout for t in self.outputs["depth"].tracks]
        self.costs_for(already)
        new_lifts: list[int] = []

        def lift_and_cost(i: int):
            if self.outputs["depth"].get(i) is None:
                new_lifts.append(i)
                self._lifted(i, StageContext(cancel_event=ctx.cancel_event))
            return self.costs_for([i])[i]

        scores = self.outputs["plausibility"]
        sel, costs = select(
            scores.plausibility,
            lift_and_cost,
            c.eps,
            lift_all=c.lift_all or c.fallback == "min-cost",
            fallback=c.fallback,
            diagnostics={d.rollout: d for d in scores.diagnostics},
            use_diagnostics=c.use_diagnostics,
            first_frame_max=c.first_frame_max,
            camera_motion_max_px=c.camera_motion_max_px,
            ctx=ctx,
        )
        if new_lifts:
            note_on_demand(self.records, "tracking", new_lifts)
            note_on_demand(self.records, "depth", new_lifts)
        out = SelectionResult(selection=sel, costs=tuple(costs[i] for i in sorted(costs)))
        acc = "none" if sel.accepted is None else str(sel.accepted)
        return out, "eq5-sequential", f"accepted {acc}; lifted {len(sel.lifted_order)} of {len(sel.order)}"

    def accepted_rollout(self) -> int | None:
        """The rollout selection accepted (None before selection or when it accepted none)."""
        sel: SelectionResult | None = self.outputs.get("selection")
        return None if sel is None else sel.selection.accepted

    def _stage_grasp(self, ctx):
        if self.accepted_rollout() is None:
            raise NoRolloutAccepted("no rollout accepted (use --fallback min-cost to take the cheapest)")
        return self.compute_grasp(ctx)

    def compute_grasp(self, ctx) -> tuple[Grasp, str, str]:
        """A grasp on the program's grasp object, with the backend name and the record's note."""
        g = grasp_program_object(self.backends.grasp, self.outputs["observation"], self.outputs["keypoints"],
                                 self.program, ctx)
        return g, g.backend, f"{g.object_name}: width {g.width * 1000:.1f} mm, quality {g.quality:.2f}"

    def _stage_retarget(self, ctx):
        i = self.accepted_rollout()
        if i is None:
            raise NoRolloutAccepted("no rollout accepted")
        traj = self.retarget_rollout(i)
        return traj, "kabsch", f"rollout {i}: {describe_fit(traj.fit_residual)}"

    def retarget_rollout(self, i: int, grasp: Grasp | None = None) -> Trajectory:
        """xi0 from rollout i (lifting it if needed) and the grasp (the grasp stage's by default)."""
        tr3 = self._lifted(i, StageContext())
        kp: Keypoints = self.outputs["keypoints"]
        return retarget(tr3, grasped_mask(self.program, kp.instance_ids), grasp or self.outputs["grasp"])

    def _stage_optimize(self, ctx):
        res = self.optimize_from(self.outputs["retarget"], ctx)
        tr = res.trace
        return res, "slsqp", (f"objective {tr.objective[0]:.4g} -> {tr.objective[-1]:.4g} in {tr.nit} iterations"
                              f" ({tr.message})")

    def optimize_from(self, xi0: Trajectory, ctx: StageContext | None = None) -> OptimizeResult:
        """Eq. 6 from `xi0` under the current program (the optimize stage's work)."""
        kp: Keypoints = self.outputs["keypoints"]
        grasped = grasped_mask(self.program, kp.instance_ids)
        evaluator = self.sandbox.evaluator(self.program, grasped)
        traj, trace = optimize(xi0, kp.xyz, grasped, evaluator, self.scope_mask(), self.program.names,
                               self.config.optimize, ctx, scene_xyz=self._scene_of(xi0))
        return OptimizeResult(trajectory=traj, trace=trace)

    def _scene_of(self, xi0: Trajectory) -> np.ndarray | None:
        """(T, K, 3): the lifted tracks of the rollout `xi0` was retargeted from (the video's scene
        around the grasped object); None for any other start (the observation's keypoints, static)."""
        if not xi0.source.startswith("retarget:"):
            return None
        try:
            tr3 = self.outputs["depth"].get(int(xi0.source.split(":", 1)[1]))
        except (ValueError, KeyError, AttributeError):
            return None
        if tr3 is None or tr3.xyz.shape[0] != xi0.T_world_ee.shape[0]:
            return None
        grasped = grasped_mask(self.program, self.outputs["keypoints"].instance_ids)
        return tr3.xyz if np.isfinite(tr3.xyz[:, ~grasped]).all() else None

    def _stage_execute(self, ctx):
        traj = self.outputs["optimize"].trajectory
        if self.world is None:  # an imported scene: plan and pre-flight on the Nova 2 (and run it on a simulator)
            from pipeline.execute.plan_only import execute_imported  # heavy: loads pinocchio for the arm model

            ex = execute_imported(self, traj, ctx)
            return ex, ex.verdict.source, ex.verdict.reason
        ex = self.execute_trajectory(traj)
        return ex, ex.verdict.source, ex.verdict.reason

    def record_execution(self, execution: Execution, *, backend: str, note: str = "",
                         duration_s: float = 0.0) -> StageRecord:
        """Store an execution made outside the stage graph (a dispatch to a robot) as the execute stage's
        newest version; `backend` names who executed it (e.g. "dobot:127.0.0.2")."""
        if not isinstance(execution, Execution):
            raise TypeError(f"record_execution: expected an Execution, got {type(execution).__name__}")
        self.outputs["execute"] = execution
        return self._record("execute", "done", backend, duration_s, note=note)

    def execute_trajectory(self, traj: Trajectory, grasp: Grasp | None = None) -> Execution:
        """Run a trajectory on the embedded tabletop; its success check judges the trial."""
        if self.world is None:
            raise RuntimeError("execute: no executor for an imported scene (dispatch to a robot instead)")
        return TabletopExecutor(self.world).execute(traj, grasp or self.outputs["grasp"])
