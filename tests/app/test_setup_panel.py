"""The Scene setup tab and its actions, server-side: an imported scene with nothing but the RGB-D gets
its masks (GrabCut), keypoints, program, rollouts and depth; every action is a new version that makes
the stages downstream stale; paths outside the allowed roots and bad values are messages; the VLM's
key never reaches the session's files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from emboalign_viz.app.data_roots import DataRoots, PathNotAllowed
from emboalign_viz.app.opening import open_state
from emboalign_viz.app.restore import ROLLOUTS_JSON, trial_from_session
from emboalign_viz.app.setup_actions import SceneSetup, SetupOptions
from emboalign_viz.app.setup_edits import (
    put_mask,
    template_program,
    with_grasp_keypoint,
)
from emboalign_viz.cli.imports import import_scene
from emboalign_viz.store import Session
from pipeline.constraints import parse_program
from pipeline.depth.files import FileDepth
from pipeline.rollouts.folder import FolderVideos
from tests.app.synthetic_trial import wait_for
from tests.scene_import._scene import write_rollouts, write_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The embedded world rendered at full resolution as files, with 3 rollout videos and their depth."""
    s = write_scene(tmp_path_factory.mktemp("setup-scene"))
    w, h = s.obs.rgb.shape[1], s.obs.rgb.shape[0]
    s.extra["videos"], s.extra["depth"] = write_rollouts(s, n=3, t=24, fps=10.0, size=(w, h))
    return s


def import_bare(scene, store):
    """A session from the RGB-D, intrinsics and extrinsics alone: no masks, program or rollouts."""
    return import_scene(rgb=scene.rgb, depth=scene.depth_png, intrinsics=scene.K_txt, extrinsics=scene.T_txt,
                        instruction=scene.obs.instruction, store=store)


@pytest.fixture
def setup(scene, tmp_path):
    """(SceneSetup over the bare imported session's store, the AppState); --data-root is the scene folder."""
    res = import_bare(scene, tmp_path / "store")
    state = open_state(res["session"])
    messages: list[str] = []
    actions = SceneSetup(state, SetupOptions(data_roots=(str(scene.root),)), report=messages.append)
    actions.messages = messages
    yield actions, state
    state.close()


def truth_box(scene, name: str, margin: int = 8) -> tuple[float, float, float, float]:
    iid = next(k for k, v in scene.obs.instance_names.items() if v == name)
    vv, uu = np.nonzero(scene.obs.instance_masks == iid)
    h, w = scene.obs.instance_masks.shape
    return (max(0, uu.min() - margin), max(0, vv.min() - margin), min(w, uu.max() + margin), min(h, vv.max() + margin))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / float((a | b).sum())


def done(actions: SceneSetup, state, result) -> str:
    ok, msg = result
    assert ok, msg
    assert state.wait_idle(120)
    return actions.last_message


def objects(scene) -> list[str]:
    return [scene.obs.instance_names[k] for k in sorted(scene.obs.instance_names)
            if (scene.obs.instance_masks == k).sum() > 200]


def test_masks_by_grabcut_are_new_observation_versions(setup, scene):
    actions, state = setup
    trial = state.trial
    assert trial.state("keypoints") != "done" and trial.missing_input("keypoints")
    first, second = objects(scene)[:2]
    msg = done(actions, state, actions.segment("obj_a", truth_box(scene, first)))
    assert "opencv:grabcut" in msg and "mask 1" in msg, msg
    obs = state.output("observation")
    assert obs.instance_names == {1: "obj_a"} and obs.backend.endswith("+masks:opencv:grabcut")
    truth = scene.obs.instance_masks == next(k for k, v in scene.obs.instance_names.items() if v == first)
    assert iou(obs.instance_masks == 1, truth) > 0.7
    rec = state.session.latest_record("observation", "done")
    assert rec.version == 2 and "grabcut" in rec.note
    assert trial.missing_input("keypoints") is None

    done(actions, state, actions.propose_keypoints())
    assert state.output("keypoints").count > 0 and set(state.output("keypoints").object_names) == {"obj_a"}
    done(actions, state, actions.segment("obj_b", truth_box(scene, second)))
    assert trial.state("keypoints") == "stale"  # the masks changed under them
    assert sorted(state.output("observation").instance_names.values()) == ["obj_a", "obj_b"]
    done(actions, state, actions.rename(1, "first block"))
    assert state.output("observation").instance_names[1] == "first_block"
    # segment mask 2 again from a point on the object, then delete mask 1: ids stay 1..n
    vv, uu = np.nonzero(state.output("observation").instance_masks == 2)
    done(actions, state, actions.segment("obj_b", truth_box(scene, second), points=[(uu.mean(), vv.mean())],
                                         replace_id=2))
    done(actions, state, actions.delete(1))
    obs = state.output("observation")
    assert obs.instance_names == {1: "obj_b"} and set(np.unique(obs.instance_masks)) == {0, 1}
    assert state.session.latest_record("observation", "done").version == 6
    # a reopened session has the masks and the edit count (its observation is not stale)
    again = trial_from_session(Session.load(state.session.path))
    try:
        assert again.outputs["observation"].instance_names == {1: "obj_b"}
        assert again.state("observation") == "done"
    finally:
        again.close()


def test_a_mask_never_takes_another_objects_pixels():
    from tests.store import synthetic as S

    obs = S.observation()
    full = np.ones(obs.instance_masks.shape, bool)
    new = put_mask(obs, full, "table_cloth", "opencv:grabcut")
    k = max(new.instance_names)
    for iid in obs.instance_names:
        assert np.array_equal(new.instance_masks == iid, obs.instance_masks == iid)
    assert (new.instance_masks == k).sum() == (obs.instance_masks == 0).sum()


def test_keypoints_template_and_grasp_keypoint(setup, scene):
    actions, state = setup
    first, second = objects(scene)[:2]
    done(actions, state, actions.segment("obj_a", truth_box(scene, first)))
    done(actions, state, actions.segment("obj_b", truth_box(scene, second)))
    done(actions, state, actions.propose_keypoints())
    kp = state.output("keypoints")
    ok, text = actions.template(grasp=1)
    assert ok
    for k in range(kp.count):
        assert f"#   {k}: {kp.object_names[k]}" in text
    prog = parse_program(text)
    assert prog.program_error is None and prog.grasp_keypoint == 1 and all(c.error is None for c in prog.constraints)
    assert not actions.set_grasp_keypoint(0)[0]  # no program yet: a message
    state.trial.set_program(text)
    v = state.trial.program.version
    done(actions, state, actions.set_grasp_keypoint(kp.count - 1))
    assert state.trial.program.version == v + 1 and state.trial.program.grasp_keypoint == kp.count - 1
    assert with_grasp_keypoint("x = 1\n", 3).endswith("grasp_keypoint = 3\n")
    with pytest.raises(ValueError, match="no keypoints"):
        template_program(state.output("observation"), None)


def test_rollouts_and_depth_folders_load_persist_and_reopen(setup, scene):
    actions, state = setup
    done(actions, state, actions.segment("obj_a", truth_box(scene, objects(scene)[0])))
    done(actions, state, actions.propose_keypoints())
    msg = done(actions, state, actions.load_rollouts(str(scene.extra["videos"])))
    assert "3 videos" in msg, msg
    rs = state.output("rollouts")
    assert rs.count == 3 and state.trial.config.n_rollouts == 3
    data = json.loads((state.session.path / ROLLOUTS_JSON).read_text())
    assert data["folder"] == str(scene.extra["videos"].resolve()) and data["depth_folder"] is None
    assert len(data["videos"]) == 3 and data["set_up_in_app"] is True
    assert state.trial.missing_input("depth")
    done(actions, state, actions.load_rollout_depth(str(scene.extra["depth"])))
    assert state.trial.missing_input("depth") is None
    data = json.loads((state.session.path / ROLLOUTS_JSON).read_text())
    assert data["depth_folder"] == str(scene.extra["depth"].resolve())
    assert data["depth_order"] == ["rollout_0", "rollout_1", "rollout_2"]
    v = state.session.latest_record("rollouts", "done").version
    done(actions, state, actions.load_rollouts(str(scene.extra["videos"])))  # same folder again: a new version
    assert state.session.latest_record("rollouts", "done").version == v + 1
    state.trial.set_program(actions.template()[1])  # restore loads stages in order, up to the first missing
    again = trial_from_session(Session.load(state.session.path))
    try:
        assert isinstance(again.backends.video, FolderVideos) and isinstance(again.backends.depth, FileDepth)
        assert again.backends.depth.order == ["rollout_0", "rollout_1", "rollout_2"]
        assert again.state("rollouts") == "done" and again.missing_input("depth") is None
    finally:
        again.close()


def test_backends_by_name_go_to_the_manifest(setup, scene):
    actions, state = setup
    depth = str(scene.extra["depth"])
    done(actions, state, actions.choose_backend("depth", f"files:{depth}"))
    assert state.session.backends["depth"] == f"files:{scene.extra['depth'].resolve()}"
    done(actions, state, actions.choose_backend("video", "command:python make.py --out {out_dir} --n {n}"))
    assert Session.load(state.session.path).backends["video"].startswith("command:python make.py")
    assert state.trial.missing_input("rollouts") is None
    again = trial_from_session(Session.load(state.session.path))
    try:
        assert again.backends.video.name.startswith("command:") and again.missing_input("depth") is None
    finally:
        again.close()
    refused = SceneSetup(state, SetupOptions.build(host="0.0.0.0"))
    ok, msg = refused.choose_backend("video", "command:rm -rf {out_dir}")
    assert not ok and "loopback" in msg


def test_paths_outside_the_roots_are_refused(setup, scene, tmp_path):
    actions, state = setup
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    roots = actions.roots.describe()
    assert str(scene.root.resolve()) in roots and str(state.session.path.parent.resolve()) in roots
    link = scene.root / "link-out"
    if not link.exists():
        os.symlink(outside, link)
    for path in (str(outside), f"{scene.root}/../{outside.name}", str(link), f"{scene.root}/videos/../../.."):
        for action in (actions.load_rollouts, actions.load_rollout_depth, actions.load_rekep):
            ok, msg = action(path)
            assert not ok and "outside the allowed roots" in msg and path in msg and str(scene.root.resolve()) in msg
    assert not state.busy and state.session.latest_record("rollouts") is None
    with pytest.raises(PathNotAllowed, match="no path"):
        DataRoots.of([scene.root]).check("  ")
    assert DataRoots.of([scene.root]).check(f"{scene.root}/videos/../videos") == scene.extra["videos"].resolve()


def test_bad_values_are_messages(setup, scene):
    actions, state = setup
    box = truth_box(scene, objects(scene)[0])
    w = scene.obs.rgb.shape[1]
    bad = [actions.segment("", box), actions.segment("a b c" * 20, box), actions.segment("x", (0, 0, w + 50, 10)),
           actions.segment("x", None), actions.segment("x", (1, 2, 3)), actions.segment("x", box, points=[(-1, 5)]),
           actions.segment("x", box, replace_id=7), actions.delete(3), actions.rename(1, "y"),
           actions.propose_keypoints(), actions.set_grasp_keypoint(0), actions.template()[0:2],
           actions.load_rollouts(""), actions.load_rollouts(str(scene.root)),  # a folder without videos
           actions.load_rekep(str(scene.root)), actions.choose_backend("video", "nonsense"),
           actions.choose_backend("depth", "embedded"), actions.choose_backend("plausibility", "x"),
           actions.ask_vlm("ftp://nowhere", "m"), actions.ask_vlm("http://127.0.0.1:9/v1", "m")]
    for ok, msg in bad:
        assert not ok and msg, msg
    assert not state.busy and state.session.latest_record("observation", "done").version == 1
    done(actions, state, actions.segment("obj", box))
    ok, _ = actions.segment("obj", box)
    assert not ok  # the name is taken
    for ok, msg in (actions.choose_backend("video", "command:run {nope}"), actions.choose_backend("video", "wan"),
                    actions.choose_backend("depth", "command:")):
        assert not ok and msg, msg


def test_vlm_key_comes_from_the_environment_and_is_never_stored(setup, scene, monkeypatch):
    from tests.models.test_vlm import ChatServer

    key = "sk-setup-secret-0123456789"
    monkeypatch.setenv("EMBOALIGN_VLM_API_KEY", key)
    actions, state = setup
    done(actions, state, actions.segment("obj_a", truth_box(scene, objects(scene)[0])))
    done(actions, state, actions.segment("obj_b", truth_box(scene, objects(scene)[1])))
    done(actions, state, actions.propose_keypoints())
    chat = ChatServer()
    try:
        msg = done(actions, state, actions.ask_vlm(chat.base_url, "test-vlm-7b"))
        assert "test-vlm-7b" in msg and key not in msg, msg
        assert chat.requests[0]["headers"]["Authorization"] == f"Bearer {key}"
        chat.reply = (401, json.dumps({"error": {"message": f"bad key {key}"}}).encode())
        done(actions, state, actions.ask_vlm(chat.base_url, "test-vlm-7b"))
        assert "failed" in actions.last_message and key not in actions.last_message
    finally:
        chat.close()
    prog = state.trial.program
    assert prog.origin == "vlm" and prog.backend == "vlm:test-vlm-7b"
    for path in state.session.path.rglob("*"):
        if path.is_file():
            assert key.encode() not in path.read_bytes(), path
    assert all(key not in m for m in actions.messages)


def test_the_panel_in_the_app(scene, tmp_path, server):
    from emboalign_viz.app.server import serve

    state = open_state(import_bare(scene, tmp_path / "store")["session"])
    app = serve(state, server, setup=SetupOptions(data_roots=(str(scene.root),)))
    try:
        view = app.view_for_server()
        panel = view.setup
        assert "✗ **missing**" in panel.needs.content and "GrabCut" in panel.segmenter.content
        assert str(scene.root.resolve()) in panel.roots_text.content
        # two corner clicks on the image in the 3D view set the box
        panel.pick_3d.value = True
        panel._show_pick_image()
        cam = state.output("observation").camera
        u0, v0, u1, v1 = truth_box(scene, objects(scene)[0])
        for u, v in ((u1, v1), (u0, v0)):
            ray = cam.T_world_cam[:3, :3] @ np.linalg.solve(cam.K, [u, v, 1.0])
            assert panel.pick_at(cam.T_world_cam[:3, 3], ray) is not None
        assert parse_box(panel.box.value) == pytest.approx((u0, v0, u1, v1), abs=0.2)
        panel.name.value = "obj_a"
        panel.add_button.value = True  # click
        assert wait_for(lambda: "mask 1" in panel.message.content, 60), panel.message.content
        assert state.wait_idle(30)
        assert "obj_a" in panel.mask_pick.options[-1]
        panel.propose_button.value = True
        assert wait_for(lambda: state.output("keypoints") is not None, 60)
        assert state.wait_idle(30)
        panel.template_button.value = True
        assert wait_for(lambda: "grasp_keypoint = 0" in view.constraints.editor.value, 10)
        panel.box.value = "1, 2, x"
        panel.add_button.value = True
        assert wait_for(lambda: "⚠" in panel.message.content, 10)
        view.remove()
    finally:
        app._stop.set()
        state.close()


def parse_box(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(","))


def test_masks_from_sam_when_its_weights_are_configured(scene, tmp_path):
    """A tiny random SAM (shapes and bookkeeping only: its masks mean nothing) takes GrabCut's place."""
    from tests.scene_import.test_import_sam import _tiny_sam

    res = import_bare(scene, tmp_path / "store")
    state = open_state(res["session"])
    try:
        options = SetupOptions(sam_model=_tiny_sam())
        actions = SceneSetup(state, options)
        assert actions.segmenter_name == "sam" and options.segmenter_label().startswith("SAM / SAM2")
        first = objects(scene)[0]
        msg = done(actions, state, actions.segment("obj_a", truth_box(scene, first)))
        obs = state.output("observation")
        assert obs.instance_names == {1: "obj_a"}, msg
        assert "grabcut" not in obs.backend and "sam" in obs.backend.lower(), obs.backend
        assert obs.instance_masks.shape == scene.obs.instance_masks.shape
        assert state.session.latest_record("observation", "done").version == 2
    finally:
        state.close()
    # Without weights the app says which segmenter it uses and how to get SAM.
    plain = SetupOptions.build(environ={})
    assert plain.segmenter_label().startswith("GrabCut") and "--sam-checkpoint" in plain.segmenter_label()
    env = SetupOptions.build(environ={"EMBOALIGN_SAM_CHECKPOINT": "/models/sam"})
    assert env.sam_checkpoint == "/models/sam" and "EMBOALIGN_SAM_CHECKPOINT" in env.segmenter_label()
