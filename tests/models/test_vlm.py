"""The OpenAI-compatible VLM client against a real HTTP server on loopback that answers like the API."""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np
import pytest

from emboalign_viz.runner import SessionRecorder
from emboalign_viz.store.sessions import SessionStore
from pipeline.constraints import check_program, parse_program
from pipeline.constraints.base import VlmAnswer
from pipeline.constraints.openai import OpenAIChatConfig, OpenAIChatVLM, VlmError
from pipeline.constraints.prompt import EXAMPLE_PROGRAM, build_prompt, extract_program
from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import Camera, Keypoints, Observation
from pipeline.graph.trial import Trial

KEY = "sk-test-0123456789abcdef"
MODEL = "test-vlm-7b"

PROGRAM = '''# Stage 1: grasp keypoint 0. Stage 2: put it 5 cm above keypoint 1.
def stage1_subgoal_constraint1(end_effector, keypoints):
    """The gripper is at keypoint 0."""
    return np.linalg.norm(end_effector - keypoints[0]) - 0.01


def stage2_subgoal_constraint1(end_effector, keypoints):
    """Keypoint 0 ends 5 cm above keypoint 1."""
    return np.linalg.norm(keypoints[0] - keypoints[1] - np.array([0.0, 0.0, 0.05])) - 0.015


def stage2_path_constraint1(end_effector, keypoints):
    """Keep holding the object of keypoint 0."""
    return get_grasping_cost_by_keypoint_idx(0)


num_stages = 2
grasp_keypoints = [0, -1]
release_keypoints = [-1, 0]
'''

GOOD_ANSWER = "The block must be grasped first, then placed.\n\n```python\n" + PROGRAM + "```\n\nThat is all."

BAD_PROGRAM = '''def stage1_subgoal_constraint1(end_effector, keypoints):
    """Uses a forbidden import."""
    import os
    return 0.0


def stage1_subgoal_constraint2(end_effector, keypoints):
    """Fine."""
    return np.linalg.norm(end_effector - keypoints[1]) - 0.01


def stage1_path_constraint1(end_effector, keypoints):
    """Indexes past the keypoints (a run-time error)."""
    return np.linalg.norm(keypoints[99])
'''


def completion(content: str, **extra) -> dict:
    return {
        "id": "chatcmpl-1", "object": "chat.completion", "model": MODEL,
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 1200, "completion_tokens": 300, "total_tokens": 1500},
        **extra,
    }


class ChatServer:
    """A chat-completions server on 127.0.0.1: `reply` is (status, body bytes) or "hang"."""

    def __init__(self):
        self.requests: list[dict] = []
        self.reply: tuple[int, bytes] | str = (200, json.dumps(completion(GOOD_ANSWER)).encode())
        self.release = threading.Event()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep pytest output clean
                pass

            def do_POST(self):
                n = int(self.headers.get("Content-Length", 0))
                body = self.rfile.read(n)
                outer.requests.append({"path": self.path, "headers": dict(self.headers), "body": body})
                if outer.reply == "hang":
                    outer.release.wait(30)
                    return
                status, data = outer.reply
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def answer(self, content: str, status: int = 200, **extra) -> None:
        self.reply = (status, json.dumps(completion(content, **extra)).encode())

    def close(self) -> None:
        self.release.set()
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture()
def server():
    s = ChatServer()
    yield s
    s.close()


def scene(K: int = 3) -> tuple[Observation, Keypoints]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
    T = np.eye(4)
    T[2, 3] = 1.0  # not the identity: a calibrated, robot-framed scene
    cam = Camera(K=np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]), T_world_cam=T, width=64, height=48)
    obs = Observation(rgb=rgb, depth=np.ones((48, 64), np.float32), camera=cam, instruction="put the cube on the plate",
                      instance_masks=np.zeros((48, 64), np.int32), instance_names={1: "cube", 2: "plate"},
                      backend="test")
    annotated = rgb.copy()
    annotated[:8, :8] = 255
    kp = Keypoints(uv=rng.uniform(5, 40, size=(K, 2)), xyz=np.array([[0.4, 0.0, 0.03], [0.5, 0.1, 0.01], [0.5, 0.12, 0.01]])[:K],
                   instance_ids=np.array([1, 2, 2][:K], np.int32), object_names=("cube", "plate", "plate")[:K],
                   kinds=("interior", "interior", "extremum")[:K], annotated_rgb=annotated, crowded=(), backend="test")
    return obs, kp


def vlm(server: ChatServer, **kw) -> OpenAIChatVLM:
    cfg = OpenAIChatConfig(base_url=server.base_url, model=MODEL, api_key=KEY, **{"timeout_s": 10.0, **kw})
    return OpenAIChatVLM(cfg)


def test_good_answer_is_parsed_and_the_request_is_complete(server):
    obs, kp = scene()
    ans = vlm(server).write(obs, kp, StageContext())
    assert isinstance(ans, VlmAnswer)
    assert ans.source.strip() == PROGRAM.strip()  # prose around the block dropped
    md = ans.metadata
    assert md["model"] == MODEL and md["base_url"] == server.base_url
    assert md["raw_answer"] == GOOD_ANSWER and md["parse_errors"] == [] and md["eval_errors"] == []
    assert md["usage"]["total_tokens"] == 1500
    assert "put the cube on the plate" in md["prompt"]
    json.dumps(md)  # storable in the session as it is

    (req,) = server.requests
    assert req["path"] == "/v1/chat/completions"
    assert req["headers"]["Authorization"] == f"Bearer {KEY}"
    body = json.loads(req["body"])
    assert body["model"] == MODEL and body["temperature"] == 0.0 and body["max_tokens"] == 2048
    (msg,) = body["messages"]
    text = next(p["text"] for p in msg["content"] if p["type"] == "text")
    url = next(p["image_url"]["url"] for p in msg["content"] if p["type"] == "image_url")
    assert text == md["prompt"] and "put the cube on the plate" in text
    assert url.startswith("data:image/png;base64,")
    png = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8)
    assert png[:4].tobytes() == b"\x89PNG"
    decoded = cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(decoded, kp.annotated_rgb)  # the annotated image, losslessly


def test_prompt_explains_the_contract():
    obs, kp = scene()
    p = build_prompt(obs.instruction, kp)
    for needle in ("stage{N}_subgoal_constraint{M}(end_effector, keypoints)", "stage{N}_path_constraint{M}",
                   "<= 0 when the constraint is satisfied", "0-based", "num_stages", "grasp_keypoints",
                   "release_keypoints", "get_grasping_cost_by_keypoint_idx", "np.linalg.{det, inv, norm, solve}",
                   "arctan2", "```python", "robot base frame", "1: plate, interior, (+0.500, +0.100, +0.010)"):
        assert needle in p, needle
    assert "np.load" not in p and "np.save" not in p
    cam = build_prompt(obs.instruction, kp, camera_framed=True, include_positions=False)
    assert "camera frame" in cam and "(+0.500" not in cam


def test_api_key_never_in_logs_or_repr(server, caplog):
    obs, kp = scene()
    v = vlm(server)
    with caplog.at_level("DEBUG"):
        v.write(obs, kp, StageContext())
    assert KEY not in caplog.text and KEY not in repr(v.config)
    server.reply = (401, json.dumps({"error": {"message": f"Incorrect API key provided: {KEY}"}}).encode())
    with pytest.raises(VlmError) as e:
        v.write(obs, kp, StageContext())
    assert e.value.status == 401 and "HTTP 401" in str(e.value) and "Incorrect API key" in str(e.value)
    assert KEY not in str(e.value) and KEY not in (e.value.raw_answer or "")


def test_no_code_block_is_an_error_that_keeps_the_raw_answer(server):
    obs, kp = scene()
    prose = "I think the robot should pick up the cube and put it on the plate."
    server.answer(prose)
    with pytest.raises(VlmError) as e:
        vlm(server).write(obs, kp, StageContext())
    assert "no ```python code block" in str(e.value) and server.base_url in str(e.value)
    assert e.value.raw_answer == prose and "put the cube on the plate" in e.value.prompt


def test_invalid_json_and_missing_choices(server):
    obs, kp = scene()
    server.reply = (200, b"<html>502 Bad Gateway</html>")
    with pytest.raises(VlmError) as e:
        vlm(server).write(obs, kp, StageContext())
    assert "not JSON" in str(e.value) and "chat completions" in str(e.value) and server.base_url in str(e.value)
    assert e.value.raw_answer == "<html>502 Bad Gateway</html>"
    server.reply = (200, json.dumps({"id": "x", "object": "chat.completion"}).encode())
    with pytest.raises(VlmError, match=r"without 'choices' \(expected choices\[0\]\.message\.content\)"):
        vlm(server).write(obs, kp, StageContext())
    server.reply = (500, b'{"error": {"message": "model overloaded"}}')
    with pytest.raises(VlmError, match="HTTP 500.*model overloaded"):
        vlm(server).write(obs, kp, StageContext())


def test_a_server_that_never_answers_times_out(server):
    obs, kp = scene()
    server.reply = "hang"
    t0 = time.monotonic()
    with pytest.raises(VlmError, match=r"no answer from .* within timeout_s = 1 s"):
        vlm(server, timeout_s=1.0).write(obs, kp, StageContext())
    assert time.monotonic() - t0 < 3.0


def test_unreachable_server():
    obs, kp = scene()
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    cfg = OpenAIChatConfig(base_url=f"http://127.0.0.1:{port}/v1", model=MODEL, timeout_s=2.0)
    with pytest.raises(VlmError, match=r"could not reach http://127\.0\.0\.1:\d+/v1/chat/completions"):
        OpenAIChatVLM(cfg).write(obs, kp, StageContext())


def test_a_program_that_fails_to_compile_keeps_per_constraint_errors(server):
    obs, kp = scene()
    server.answer("```python\n" + BAD_PROGRAM + "```")
    ans = vlm(server).write(obs, kp, StageContext())
    assert ans.source.strip() == BAD_PROGRAM.strip()
    errs = ans.metadata["parse_errors"]
    assert len(errs) == 1 and errs[0].startswith("stage1_subgoal_constraint1:") and "imports are not allowed" in errs[0]
    (ev,) = ans.metadata["eval_errors"]
    assert "stage1_path_constraint1" in ev and "IndexError" in ev
    prog = parse_program(ans.source)
    by = {c.name: c.error for c in prog.constraints}
    assert "imports are not allowed" in by["stage1_subgoal_constraint1"]
    assert by["stage1_subgoal_constraint2"] is None


def test_extract_program_tolerates_prose_and_a_cut_off_block():
    assert extract_program("Here:\n```py\nx = 1\n```\nand\n```python\ny = 2\n```\nbye")[0] == "x = 1\n\n\ny = 2\n"
    src, notes = extract_program("Plan.\n```\ndef f(a):\n    return a\n```")
    assert src == "def f(a):\n    return a\n" and notes == []
    src, notes = extract_program("```json\n{}\n```")
    assert src is None
    src, notes = extract_program("Sure.\n```python\ndef stage1_subgoal_constraint1(end_effector, keypoints):\n    return 0")
    assert src.startswith("def stage1") and "unterminated" in notes[0]


def test_config_from_flags_then_environment():
    env = {"EMBOALIGN_VLM_BASE_URL": "http://gpu-box:8000/v1/", "EMBOALIGN_VLM_MODEL": "Qwen/Qwen2.5-VL-7B-Instruct",
           "OPENAI_API_KEY": "sk-openai", "EMBOALIGN_VLM_API_KEY": "sk-emboalign"}
    c = OpenAIChatConfig.from_env(environ=env)
    assert c.base_url == "http://gpu-box:8000/v1" and c.model == "Qwen/Qwen2.5-VL-7B-Instruct"
    assert c.api_key == "sk-emboalign" and c.endpoint == "http://gpu-box:8000/v1/chat/completions"
    c = OpenAIChatConfig.from_env(base_url="http://h:1/v1/chat/completions", model="m", api_key="k",
                                  environ={"OPENAI_API_KEY": "sk-openai"})
    assert (c.base_url, c.model, c.api_key) == ("http://h:1/v1", "m", "k")
    assert OpenAIChatConfig.from_env(environ={"OPENAI_API_KEY": "sk-openai"}).api_key == "sk-openai"
    d = OpenAIChatConfig.from_env(environ={})
    assert d.api_key is None and d.base_url == "https://api.openai.com/v1"
    assert OpenAIChatVLM(c).name == "vlm:m"
    with pytest.raises(ValueError, match="base_url"):
        OpenAIChatConfig(base_url="gpu-box:8000")


def test_through_the_stage_graph_on_the_embedded_tabletop(server):
    trial = Trial(PipelineConfig(task="stack", seed=0, n_rollouts=3, n_frames=12))
    try:
        trial.backends.vlm = vlm(server)
        for stage in ("observation", "keypoints", "constraints"):
            rec = trial.run_stage(stage)
            assert rec.state == "done", rec
        prog = trial.program
        assert prog.origin == "vlm" and prog.backend == f"vlm:{MODEL}"
        assert trial.records["constraints"].backend == f"vlm:{MODEL}"
        assert trial.records["constraints"].params["backend"] == f"vlm:{MODEL}"
        assert [c.error for c in prog.constraints] == [None, None, None]
        assert prog.num_stages == 2 and prog.grasp_keypoint == 0 and prog.release_keypoints == (-1, 0)
        meta = trial._vlm_meta
        assert meta["raw_answer"] == GOOD_ANSWER and trial.outputs["observation"].instruction in meta["prompt"]
        kp = trial.outputs["keypoints"]
        assert f"there are {kp.count} keypoints" in meta["prompt"]
        body = json.loads(server.requests[-1]["body"])
        url = body["messages"][0]["content"][1]["image_url"]["url"]
        png = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8)
        decoded = cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(decoded, kp.annotated_rgb)
        # A malformed answer fails the stage with the reason instead of crashing the graph.
        server.answer("no code here")
        trial.records.pop("constraints")
        rec = trial.run_stage("constraints")
        assert rec.state == "failed" and "no ```python code block" in rec.error
    finally:
        trial.close()


def test_the_prompt_example_is_a_valid_program():
    prog = parse_program(EXAMPLE_PROGRAM)
    assert prog.program_error is None and all(c.error is None for c in prog.constraints)
    assert [c.scope for c in prog.constraints] == ["goal", "goal", "path", "path"]
    report = check_program(EXAMPLE_PROGRAM + "\n", np.random.default_rng(1).normal(size=(9, 3)))
    assert report.ok, report.format_text()


def test_the_exchange_is_stored_in_the_session(server, tmp_path):
    """What was asked and answered lands beside the program version (vlm/vN/), never the API key."""
    cfg = PipelineConfig(task="stack", seed=0, n_rollouts=3, n_frames=12)
    session = SessionStore(tmp_path).create(cfg, "stack", task="stack")
    trial = Trial(cfg)
    try:
        trial.backends.vlm = vlm(server)
        trial.on_record = SessionRecorder(trial, session)
        for stage in ("observation", "keypoints", "constraints"):
            assert trial.run_stage(stage).state == "done"
        rec = session.latest_record("constraints", "done")
        assert rec.backend == f"vlm:{MODEL}"
        folder = session.path / f"vlm/v{rec.version}"
        assert (folder / "raw_answer.txt").read_text() == GOOD_ANSWER
        assert trial.outputs["observation"].instruction in (folder / "prompt.txt").read_text()
        exchange = json.loads((folder / "exchange.json").read_text())
        assert exchange["model"] == MODEL and exchange["parse_errors"] == []
        for f in folder.iterdir():
            assert KEY not in f.read_text()
        assert session.load_output("constraints").source.strip() in GOOD_ANSWER
    finally:
        trial.close()
