"""The stage graph (DESIGN.md section 5b): run the next stage, run all, re-run after an edit.

A `Trial` holds one scene and the latest output of every stage. Each stage has a fingerprint made
of its own parameters and the fingerprints of the stages it reads; a stage whose fingerprint is
unchanged since it last ran is *reused* (and says so), anything downstream of an edit is *stale*
until it runs again. Tracking and depth-and-lifting work per rollout, on demand, in the order
selection asks for them; `lift_all` lifts every rollout.

The graph never saves or draws anything itself: `on_record(record, output)` is called after every
stage so that the tool can store and log it.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from pipeline.core.config import PipelineConfig
from pipeline.core.context import Cancelled, StageContext
from pipeline.core.types import (
    STAGES,
    ConstraintProgram,
    Execution,
    Grasp,
    Keypoints,
    Lifted,
    Observation,
    OptimizeResult,
    Rollout,
    RolloutSet,
    Scores,
    SelectionResult,
    Track3D,
    Tracks,
    Trajectory,
)

# What each stage reads (its direct upstream stages).
UPSTREAM: dict[str, tuple[str, ...]] = {
    "observation": (),
    "keypoints": ("observation",),
    "constraints": ("keypoints",),
    "rollouts": ("observation",),
    "plausibility": ("rollouts",),
    "tracking": ("rollouts", "keypoints"),
    "depth": ("tracking", "observation"),
    "selection": ("plausibility", "depth", "constraints"),
    "grasp": ("selection", "observation", "constraints"),
    "retarget": ("selection", "grasp"),
    "optimize": ("retarget", "constraints"),
    "execute": ("optimize", "grasp"),
}

# The states a stage can be in, as shown by the CLI and the UI.
STATES = ("not-run", "running", "done", "reused", "stale", "failed", "skipped", "cancelled")


@dataclass(frozen=True)
class StageRecord:
    """What happened when a stage last ran."""

    stage: str
    state: str  # one of STATES
    backend: str
    params: dict[str, Any]
    fingerprint: str
    duration_s: float
    version: int  # how many times this stage has produced an output in this trial
    error: str | None = None
    note: str = ""
    started: float = 0.0  # unix time


def _fingerprint(payload: Any) -> str:
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


@dataclass
class Backends:
    """The backend of every stage with a choice of backend."""

    plausibility: Any
    tracker: Any
    depth: Any
    grasp: Any
    video: Any = None  # pipeline.rollouts.base.VideoGenerator; None: the embedded tabletop's generator
    vlm: Any = None  # pipeline.rollouts.base.ConstraintWriter; None: the embedded tabletop's recorded program

    @property
    def names(self) -> dict[str, str]:
        out = {
            "plausibility": self.plausibility.name,
            "tracking": self.tracker.name,
            "depth": self.depth.name,
            "grasp": self.grasp.name,
        }
        if self.video is not None:
            out["video"] = self.video.name
        if self.vlm is not None:
            out["vlm"] = self.vlm.name
        return out


class NoRolloutAccepted(Exception):
    """Downstream stages are skipped: selection accepted nothing and no fallback was asked for."""


class Trial:
    """One scene through the pipeline, stage by stage.

    Args:
        config: the trial's parameters.
        world: the embedded tabletop's world spec (None for an imported scene).
        observation: an imported observation (None on the embedded tabletop).
        backends: stage backends; the embedded ones by default.
        sandbox: a `pipeline.constraints.Sandbox`; one is started on first use if None.
        on_record: called with (StageRecord, output) after every stage.
    """

    _fp_key: tuple | None = None  # what the memoised fingerprints were computed for (see `fingerprint`)
    _fp_cache: dict[str, str] = {}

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
        self.config = config
        self.world = world
        self.sim_private: Any = None
        self._imported_observation = observation
        self.backends = backends or embedded_backends(self, config)
        self._sandbox = sandbox
        self._own_sandbox = sandbox is None
        self.on_record = on_record
        self.outputs: dict[str, Any] = {}
        self.records: dict[str, StageRecord] = {}
        self._versions: dict[str, int] = {s: 0 for s in STAGES}
        self.programs: list[ConstraintProgram] = []  # every version, oldest first
        self._edited_source: str | None = None
        self._vlm_meta: dict[str, Any] = {}
        self._cost_cache: dict[tuple[str, int], Any] = {}
        self._keypoint_versions: list[Keypoints] = []  # every edited version, oldest first
        self._depth_cache: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ public API

    @property
    def sandbox(self):
        if self._sandbox is None:
            from pipeline.constraints import Sandbox

            self._sandbox = Sandbox()
        return self._sandbox

    def close(self) -> None:
        if self._own_sandbox and self._sandbox is not None:
            self._sandbox.close()
            self._sandbox = None

    def __enter__(self) -> "Trial":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def state(self, stage: str) -> str:
        """The stage's state now: a stage whose inputs changed since it ran is 'stale'."""
        rec = self.records.get(stage)
        if rec is None:
            return "not-run"
        if rec.state in ("done", "reused") and rec.fingerprint != self.fingerprint(stage):
            return "stale"
        return rec.state

    def next_stage(self) -> str | None:
        """The first stage that is not up to date, or None when every stage is."""
        for s in STAGES:
            if self.state(s) not in ("done", "reused", "skipped"):
                return s
            if self.state(s) == "skipped" and self.records[s].fingerprint != self.fingerprint(s):
                return s
        return None

    def run_next(self, ctx: StageContext | None = None) -> StageRecord | None:
        s = self.next_stage()
        return None if s is None else self.run_stage(s, ctx)

    def run_all(self, ctx: StageContext | None = None, *, until: str | None = None) -> list[StageRecord]:
        """Run every stage in order (reusing what is up to date); stop after `until` if given."""
        ctx = ctx or StageContext()
        out = []
        for i, s in enumerate(STAGES):
            rec = self.run_stage(s, ctx.sub(i / len(STAGES), (i + 1) / len(STAGES)))
            out.append(rec)
            if rec.state in ("failed", "cancelled") or s == until:
                break
        return out

    def rerun_from(self, stage: str, ctx: StageContext | None = None) -> list[StageRecord]:
        """Force `stage` and everything after it to run again."""
        idx = STAGES.index(stage)
        for s in STAGES[idx:]:
            self.records.pop(s, None)
        return self.run_all(ctx)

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

    def set_program(self, source: str, *, origin: str = "edit", backend: str = "user",
                    metadata: dict[str, Any] | None = None) -> ConstraintProgram:
        """Store an edited (or imported) constraint program as a new version and make it current."""
        from pipeline.constraints import parse_program

        if metadata is not None:
            self._vlm_meta = dict(metadata)
        parent = self.programs[-1].version if self.programs else None
        prog = parse_program(
            source,
            version=(parent or 0) + 1,
            parent_version=parent,
            origin=origin,
            backend=backend,
            metadata=self._vlm_meta or None,
        )
        self._edited_source = source
        self.programs.append(prog)
        self.outputs["constraints"] = prog
        self._record("constraints", "done", backend, 0.0, note=f"version {prog.version} ({origin})")
        return prog

    def set_keypoints(self, keypoints: Keypoints, *, note: str = "edited") -> Keypoints:
        """Store edited keypoints (moved, added, deleted, renumbered) as a new version.

        Everything that reads keypoints (constraints, tracking, ...) becomes stale. The embedded
        VLM writes its program again from the edited keypoints unless the user edited the program.
        """
        old = self.outputs.get("keypoints")
        version = (old.version if old is not None else 0) + 1
        kp = replace(keypoints, version=version)
        self.outputs["keypoints"] = kp
        self._keypoint_versions.append(kp)
        self._record("keypoints", "done", "user", 0.0, note=f"version {version} ({note})")
        return kp

    def restore(self, stage: str, output: Any, *, backend: str, version: int, duration_s: float = 0.0,
                note: str = "", programs: list[ConstraintProgram] | None = None) -> StageRecord:
        """Put back a stored stage output (reopening a session) so that it counts as done, not stale."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {', '.join(STAGES)}")
        self.outputs[stage] = output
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
    def vlm_metadata(self) -> dict[str, Any]:
        """How the newest VLM-written program came about (prompt, raw answer, model, parse errors, ...)."""
        return dict(self._vlm_meta)

    @property
    def program(self) -> ConstraintProgram | None:
        return self.outputs.get("constraints")

    # ------------------------------------------------------------------ fingerprints

    def stage_params(self, stage: str) -> dict[str, Any]:
        c = self.config
        b = self.backends.names
        if stage == "observation":
            return {"task": c.task, "seed": c.seed, "width": c.width, "height": c.height,
                    "imported": self._imported_observation is not None}
        if stage == "keypoints":
            kp = self.outputs.get("keypoints")
            return {"edit_version": kp.version if kp is not None and kp.version > 1 else 1}
        if stage == "constraints":
            src = self._edited_source
            d = {"source": hashlib.sha1(src.encode()).hexdigest()[:12] if src else "vlm"}
            if "vlm" in b:
                d["backend"] = b["vlm"]
            return d
        if stage == "rollouts":
            d = {"n": c.n_rollouts, "t": c.n_frames, "seed": c.seed}
            if "video" in b:
                d["backend"] = b["video"]
            return d
        if stage == "plausibility":
            return {"backend": b["plausibility"], "C": c.plausibility_context, "M": c.plausibility_predict}
        if stage == "tracking":
            return {"backend": b["tracking"]}
        if stage == "depth":
            return {"backend": b["depth"]}
        if stage == "selection":
            return {"eps": c.eps, "lift_all": c.lift_all, "fallback": c.fallback,
                    "use_diagnostics": c.use_diagnostics, "scope_mode": c.scope_mode,
                    "first_frame_max": c.first_frame_max, "camera_motion_max_px": c.camera_motion_max_px}
        if stage == "grasp":
            return {"backend": b["grasp"]}
        if stage == "retarget":
            return {}
        if stage == "optimize":
            return {"optimize": c.optimize.__dict__, "scope_mode": c.scope_mode}
        if stage == "execute":
            return {"executor": "kinematic-sim" if self.world is not None else "none"}
        raise KeyError(stage)

    def fingerprint(self, stage: str) -> str:
        """Hash of the stage's parameters and its upstream fingerprints (what decides reuse and staleness).

        Memoised on everything `stage_params` reads (config, backends, keypoint / program versions,
        edited source, imported observation, world), so the UI can ask for every stage's state often.
        """
        key = self._fingerprint_key()
        if key != self._fp_key:
            self._fp_key, self._fp_cache = key, {}
        fp = self._fp_cache.get(stage)
        if fp is None:
            up = {u: self.fingerprint(u) for u in UPSTREAM[stage]}
            if stage == "constraints" and self.program is not None:
                up["program_version"] = self.program.version
            fp = _fingerprint({"stage": stage, "params": self.stage_params(stage), "up": up})
            self._fp_cache[stage] = fp
        return fp

    def _fingerprint_key(self) -> tuple:
        kp, prog = self.outputs.get("keypoints"), self.outputs.get("constraints")
        return (self.config, tuple(sorted(self.backends.names.items())), None if kp is None else kp.version,
                None if prog is None else (id(prog), prog.version), self._edited_source,
                self._imported_observation is not None, self.world is None)

    # ------------------------------------------------------------------ running

    def run_stage(self, stage: str, ctx: StageContext | None = None) -> StageRecord:
        """Run one stage (or reuse it if its inputs did not change)."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {', '.join(STAGES)}")
        ctx = ctx or StageContext()
        fp = self.fingerprint(stage)
        rec = self.records.get(stage)
        if rec is not None and rec.fingerprint == fp and rec.state in ("done", "reused", "skipped"):
            if rec.state == "skipped":
                return rec
            rec = replace(rec, state="reused", duration_s=0.0, note=rec.note)
            self.records[stage] = rec
            if self.on_record:
                self.on_record(rec, self.outputs.get(stage))
            ctx.progress(1.0, f"{stage}: reused")
            return rec
        for up in UPSTREAM[stage]:
            st = self.state(up)
            if st in ("skipped", "failed", "cancelled"):
                return self._record(stage, "skipped", "", 0.0, note=f"upstream {up} {st}")
            if st not in ("done", "reused"):
                sub = self.run_stage(up, ctx)
                if sub.state not in ("done", "reused"):
                    return self._record(stage, "skipped", "", 0.0, note=f"upstream {up} {sub.state}")
        started = time.time()
        t0 = time.perf_counter()
        try:
            output, backend, note = getattr(self, f"_stage_{stage}")(ctx)
        except Cancelled as e:
            return self._record(stage, "cancelled", "", time.perf_counter() - t0, error=str(e), started=started)
        except NoRolloutAccepted as e:
            return self._record(stage, "skipped", "", time.perf_counter() - t0, note=str(e), started=started)
        except Exception as e:  # a stage failure is data for the user, not a crash
            return self._record(stage, "failed", "", time.perf_counter() - t0,
                                error=f"{type(e).__name__}: {e}", started=started)
        self.outputs[stage] = output
        ctx.progress(1.0, f"{stage}: done")
        return self._record(stage, "done", backend, time.perf_counter() - t0, note=note, started=started)

    def _record(self, stage, state, backend, duration, *, error=None, note="", started=None) -> StageRecord:
        if state == "done":
            self._versions[stage] += 1
        rec = StageRecord(
            stage=stage,
            state=state,
            backend=backend,
            params=self.stage_params(stage),
            fingerprint=self.fingerprint(stage),
            duration_s=float(duration),
            version=self._versions[stage],
            error=error,
            note=note,
            started=started if started is not None else time.time(),
        )
        self.records[stage] = rec
        if self.on_record:
            self.on_record(rec, self.outputs.get(stage) if state == "done" else None)
        return rec

    # ------------------------------------------------------------------ the stages

    def _stage_observation(self, ctx):
        if self._imported_observation is not None:
            obs = self._imported_observation
            return obs, obs.backend, "imported"
        from pipeline.sim import make_world, observe

        if self.world is None or self.world.task != self.config.task or self.world.seed != self.config.seed:
            self.world = make_world(self.config.task, self.config.seed, self.config.width, self.config.height)
        obs = observe(self.world)
        return obs, obs.backend, f"task {self.config.task}, seed {self.config.seed}"

    def _stage_keypoints(self, ctx):
        from pipeline.keypoints.proposal import KeypointConfig, propose_keypoints

        kp = self.outputs.get("keypoints")
        if kp is not None and kp.version > 1:  # an edit stands until the user asks for a fresh proposal
            return kp, "user", f"version {kp.version} (edited), {kp.count} keypoints"
        kp = propose_keypoints(self.outputs["observation"], KeypointConfig(), ctx)
        return kp, kp.backend, f"{kp.count} keypoints, {len(kp.crowded)} crowded label pairs"

    def _stage_constraints(self, ctx):
        from pipeline.constraints import parse_program

        if self._edited_source is not None and self.program is not None:
            prog = self.program
            return prog, prog.backend, f"version {prog.version} ({prog.origin})"
        if self.backends.vlm is not None:
            answer = self.backends.vlm.write(self.outputs["observation"], self.outputs["keypoints"], ctx)
            source, meta, backend = answer.source, dict(answer.metadata), self.backends.vlm.name
        elif self.world is None:
            raise RuntimeError("no constraint program: import one (--constraints) or connect a VLM backend")
        else:
            from pipeline.constraints.embedded import recorded_program

            source, meta = recorded_program(self.world, self.outputs["keypoints"])
            backend = "embedded:recorded-program"
        self._vlm_meta = meta
        parent = self.programs[-1].version if self.programs else None
        prog = parse_program(source, version=(parent or 0) + 1, parent_version=parent, origin="vlm",
                             backend=backend, metadata=meta)
        self.programs.append(prog)
        failed = [c.name for c in prog.constraints if c.error]
        note = f"{len(prog.constraints)} constraints"
        if prog.program_error:
            note += f"; program error: {prog.program_error}"
        if failed:
            note += f"; failed to compile (excluded from costs): {', '.join(failed)}"
        return prog, prog.backend, note

    def _stage_rollouts(self, ctx):
        from pipeline.sim import generate_rollouts
        from pipeline.core.video import decode_mp4, encode_mp4

        c = self.config
        if self.backends.video is not None:
            rs = self.backends.video.generate(self.outputs["observation"], c.n_rollouts, c.n_frames, c.seed, ctx)
            self.sim_private = None
            self._depth_cache.clear()
            return rs, rs.backend, f"{rs.count} rollouts x {rs.rollouts[0].frames.shape[0] if rs.count else 0} frames"
        if self.world is None:
            raise RuntimeError("rollouts: no video generator for an imported scene (import --rollouts DIR, "
                               "or pick a video backend)")
        raw, private = generate_rollouts(self.world, n=c.n_rollouts, t=c.n_frames, seed=c.seed, ctx=ctx.sub(0, 0.8))
        self.sim_private = private
        self._depth_cache.clear()
        fps = 16.0
        rollouts = []
        for i, frames in enumerate(raw):
            ctx.check()
            data = encode_mp4(frames, fps)
            rollouts.append(Rollout(index=i, frames=decode_mp4(data), fps=fps,
                                    backend="embedded:sim-vgm", video_mp4=data))
            ctx.progress(0.8 + 0.2 * (i + 1) / len(raw), f"encoded rollout {i + 1}/{len(raw)}")
        rs = RolloutSet(rollouts=tuple(rollouts), backend="embedded:sim-vgm", seed=c.seed)
        return rs, rs.backend, f"{rs.count} rollouts x {c.n_frames} frames"

    def _stage_plausibility(self, ctx):
        from pipeline.plausibility.diagnostics import diagnose

        rs: RolloutSet = self.outputs["rollouts"]
        plaus = self.backends.plausibility.score(rs, ctx.sub(0, 0.6))
        diags = []
        for i, r in enumerate(rs.rollouts):
            ctx.check()
            diags.append(diagnose(r, self.outputs["observation"]))
            ctx.progress(0.6 + 0.4 * (i + 1) / rs.count, f"diagnostics {i + 1}/{rs.count}")
        return Scores(plausibility=plaus, diagnostics=tuple(diags)), plaus.backend, (
            f"s_vis {np.min(plaus.s_vis):.4f}..{np.max(plaus.s_vis):.4f}")

    def _order(self) -> list[int]:
        """Rollouts by s_vis (most plausible first); by index when plausibility has not run."""
        if self.outputs.get("plausibility") is None:
            return list(range(self.outputs["rollouts"].count))
        s = self.outputs["plausibility"].plausibility.s_vis
        return [int(i) for i in np.argsort(s, kind="stable")]

    def _stage_tracking(self, ctx):
        self.outputs["tracking"] = Tracks(tracks=())
        todo = self._order() if self.config.lift_all else self._order()[:1]
        for j, i in enumerate(todo):
            self._ensure_tracked(i, ctx.sub(j / len(todo), (j + 1) / len(todo)))
        return self.outputs["tracking"], self.backends.tracker.name, f"tracked {len(todo)} rollout(s); more on demand"

    def _stage_depth(self, ctx):
        self.outputs["depth"] = Lifted(tracks=())
        todo = [t.rollout for t in self.outputs["tracking"].tracks]
        for j, i in enumerate(todo):
            self._ensure_lifted(i, ctx.sub(j / len(todo), (j + 1) / len(todo)))
        return self.outputs["depth"], self.backends.depth.name, f"lifted {len(todo)} rollout(s); more on demand"

    def _ensure_tracked(self, i: int, ctx: StageContext):
        tracks: Tracks = self.outputs["tracking"]
        if tracks.get(i) is None:
            kp: Keypoints = self.outputs["keypoints"]
            tr = self.backends.tracker.track(self.outputs["rollouts"].rollouts[i], kp.uv, ctx,
                                             support_mask=self.outputs["observation"].instance_masks)
            self.outputs["tracking"] = Tracks(tracks=tracks.tracks + (tr,))
        return self.outputs["tracking"].get(i)

    def _ensure_lifted(self, i: int, ctx: StageContext) -> Track3D:
        from pipeline.depth.lifting import fit_affine, lift
        from pipeline.selection.spatial import complete_tracks

        lifted: Lifted = self.outputs["depth"]
        got = lifted.get(i)
        if got is not None:
            return got
        tr2 = self._ensure_tracked(i, ctx.sub(0, 0.5))
        obs: Observation = self.outputs["observation"]
        estimate = self.backends.depth.estimate
        rollout = self.outputs["rollouts"].rollouts[i]
        if "reference_depth" in inspect.signature(estimate).parameters:
            # A relative (inverse) depth model calibrates itself on the observation's depth at frame 0
            # and ties the frames together; the affine fit below is then close to the identity.
            d_hat = estimate(rollout, ctx.sub(0.5, 0.8), reference_depth=obs.depth)
        else:
            d_hat = estimate(rollout, ctx.sub(0.5, 0.8))
        fit = fit_affine(d_hat[0], obs.depth)
        tr3 = lift(tr2, d_hat, fit, obs.camera, backend=self.backends.depth.name)
        calibrated = fit.alpha * d_hat + fit.beta
        tr3 = complete_tracks(tr3, tr2, calibrated, self.outputs["keypoints"].instance_ids, obs.camera)
        self.outputs["depth"] = Lifted(tracks=lifted.tracks + (tr3,))
        ctx.progress(1.0, f"lifted rollout {i}")
        return tr3

    def scope_mask(self) -> np.ndarray:
        from pipeline.constraints import scope_mask

        prog = self.program
        mask = scope_mask(prog, self.config.n_frames, mode=self.config.scope_mode)
        for j, c in enumerate(prog.constraints):
            if c.error:
                mask[:, j] = False
        return mask

    def costs_for(self, rollouts: list[int]) -> dict[int, Any]:
        """Eq. 4 for the given lifted rollouts under the current program (cached per version)."""
        from pipeline.constraints import spatial_cost
        from pipeline.selection.spatial import rollout_costs

        key = _fingerprint({"v": self.program.version, "mode": self.config.scope_mode})
        todo = [i for i in rollouts if (key, i) not in self._cost_cache]
        if todo:
            tracks = [self.outputs["depth"].get(i) for i in todo]
            costs = rollout_costs(self.sandbox, self.program, tracks,
                                  self.outputs["keypoints"].instance_ids, self.scope_mask(), spatial_cost)
            for i, c in zip(todo, costs):
                self._cost_cache[(key, i)] = c
        return {i: self._cost_cache[(key, i)] for i in rollouts}

    def _stage_selection(self, ctx):
        from pipeline.selection.eq5 import select

        c = self.config
        # Everything already lifted is re-scored in one batch (fast after an edit).
        already = [t.rollout for t in self.outputs["depth"].tracks]
        self.costs_for(already)
        new_lifts: list[int] = []

        def lift_and_cost(i: int):
            if self.outputs["depth"].get(i) is None:
                new_lifts.append(i)
                self._ensure_lifted(i, StageContext(cancel_event=ctx.cancel_event))
            return self.costs_for([i])[i]

        scores: Scores = self.outputs["plausibility"]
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
            self._note_on_demand("tracking", new_lifts)
            self._note_on_demand("depth", new_lifts)
        out = SelectionResult(selection=sel, costs=tuple(costs[i] for i in sorted(costs)))
        acc = "none" if sel.accepted is None else str(sel.accepted)
        return out, "eq5-sequential", f"accepted {acc}; lifted {len(sel.lifted_order)} of {len(sel.order)}"

    def _note_on_demand(self, stage: str, lifted: list[int]) -> None:
        rec = self.records.get(stage)
        if rec is not None:
            note = f"{rec.note}; +{len(lifted)} on demand for selection ({', '.join(map(str, lifted))})"
            self.records[stage] = replace(rec, note=note)

    def accepted_rollout(self) -> int | None:
        sel: SelectionResult | None = self.outputs.get("selection")
        return None if sel is None else sel.selection.accepted

    def _stage_grasp(self, ctx):
        if self.accepted_rollout() is None:
            raise NoRolloutAccepted("no rollout accepted (use --fallback min-cost to take the cheapest)")
        return self.compute_grasp(ctx)

    def compute_grasp(self, ctx) -> tuple[Grasp, str, str]:
        from pipeline.grasp.embedded import object_points

        obs: Observation = self.outputs["observation"]
        kp: Keypoints = self.outputs["keypoints"]
        prog = self.program
        if prog.grasp_keypoint is None:
            raise RuntimeError("the constraint program names no grasp keypoint")
        inst = int(kp.instance_ids[prog.grasp_keypoint])
        pts = object_points(obs, inst)
        g = self.backends.grasp.grasp(pts, None, obs.instance_names.get(inst, str(inst)), ctx)
        return g, g.backend, f"{g.object_name}: width {g.width * 1000:.1f} mm, quality {g.quality:.2f}"

    def _stage_retarget(self, ctx):
        i = self.accepted_rollout()
        if i is None:
            raise NoRolloutAccepted("no rollout accepted")
        traj = self.retarget_rollout(i)
        return traj, "kabsch", f"rollout {i}: max rigid-fit residual {np.max(traj.fit_residual) * 1000:.1f} mm"

    def retarget_rollout(self, i: int, grasp: Grasp | None = None) -> Trajectory:
        """xi0 from rollout i (lifting it if needed) and the grasp (the grasp stage's by default)."""
        from pipeline.retarget.rigid import retarget
        from pipeline.selection.spatial import grasped_mask

        tr3 = self._ensure_lifted(i, StageContext())
        kp: Keypoints = self.outputs["keypoints"]
        return retarget(tr3, grasped_mask(self.program, kp.instance_ids), grasp or self.outputs["grasp"])

    def _stage_optimize(self, ctx):
        res = self.optimize_from(self.outputs["retarget"], ctx)
        tr = res.trace
        return res, "slsqp", (f"objective {tr.objective[0]:.4g} -> {tr.objective[-1]:.4g} in {tr.nit} iterations"
                              f" ({tr.message})")

    def optimize_from(self, xi0: Trajectory, ctx: StageContext | None = None) -> OptimizeResult:
        from pipeline.optimize.solver import optimize
        from pipeline.selection.spatial import grasped_mask

        kp: Keypoints = self.outputs["keypoints"]
        grasped = grasped_mask(self.program, kp.instance_ids)
        evaluator = self.sandbox.evaluator(self.program, grasped)
        traj, trace = optimize(xi0, kp.xyz, grasped, evaluator, self.scope_mask(), self.program.names,
                               self.config.optimize, ctx)
        return OptimizeResult(trajectory=traj, trace=trace)

    def _stage_execute(self, ctx):
        traj = self.outputs["optimize"].trajectory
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
        from pipeline.sim import execute

        g: Grasp = grasp or self.outputs["grasp"]
        verdict, record = execute(self.world, traj.T_world_ee, g.T_world_grasp, g.object_name)
        return Execution(verdict=verdict, trajectory_source=traj.source, record=record)


def embedded_backends(trial: Trial, config: PipelineConfig) -> Backends:
    """The offline CPU backends. The embedded depth backend reads the simulator's rendered depth."""
    from pipeline.depth.lifting import EmbeddedDepth, EmbeddedDepthConfig
    from pipeline.grasp.embedded import AntipodalConfig, AntipodalGrasp
    from pipeline.plausibility.eq3 import EmbeddedPlausibility, EmbeddedPlausibilityConfig
    from pipeline.tracking.embedded import LKConfig, LucasKanadeTracker

    def rendered(i: int) -> np.ndarray:
        from pipeline.sim import rendered_depth

        if trial.sim_private is None:
            raise RuntimeError("embedded depth: no simulator data for these rollouts")
        if i not in trial._depth_cache:
            trial._depth_cache = {i: rendered_depth(trial.world, trial.sim_private, i)}
        return trial._depth_cache[i]

    return Backends(
        plausibility=EmbeddedPlausibility(
            EmbeddedPlausibilityConfig(context=config.plausibility_context, predict=config.plausibility_predict)
        ),
        tracker=LucasKanadeTracker(LKConfig()),
        depth=EmbeddedDepth(rendered, EmbeddedDepthConfig(seed=config.seed)),
        grasp=AntipodalGrasp(AntipodalConfig(seed=config.seed)),
    )
