"""The constraints stage's real backend: an OpenAI-compatible chat API writes the constraint program.

`OpenAIChatVLM` sends the keypoint-annotated image (PNG, as a base64 data URL) and the instruction
with the prompt of `pipeline.constraints.prompt` (ReKep / paper style). It extracts the program from
the answer's ```python block, validates it through the constraint sandbox
(`pipeline.constraints.parse_program`, then one evaluation by `check_program`) and returns a
`pipeline.constraints.base.VlmAnswer` whose metadata keeps the prompt, the raw answer and every
problem found, so that a bad program is shown and edited rather than lost.

It speaks plain HTTP through `urllib` (no client library): any server with `POST
{base_url}/chat/completions` works (OpenAI, vLLM, SGLang, Ollama, LM Studio). The API key is sent
only in the Authorization header; it is never logged and is masked in every error message.
"""

from __future__ import annotations

import base64
import hashlib
import http.client
import ipaddress
import json
import logging
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from typing import Any, Mapping

import cv2
import numpy as np

from pipeline.constraints.base import VlmAnswer
from pipeline.constraints.check import check_program
from pipeline.constraints.parse import parse_program
from pipeline.constraints.prompt import build_prompt, extract_program, is_camera_framed
from pipeline.core.config import PipelineConfig
from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation

log = logging.getLogger(__name__)

ENV_API_KEY = ("EMBOALIGN_VLM_API_KEY", "OPENAI_API_KEY")  # first one set wins
ENV_BASE_URL = "EMBOALIGN_VLM_BASE_URL"
ENV_MODEL = "EMBOALIGN_VLM_MODEL"
DEFAULT_BASE_URL = "https://api.openai.com/v1"
DEFAULT_MODEL = "gpt-4o"
MAX_RESPONSE_BYTES = 8 * 1024 * 1024


class VlmError(RuntimeError):
    """The VLM server could not be asked, or its answer holds no program.

    Attributes:
        url: The endpoint that was called.
        raw_answer: What came back (the message text, or the body when it was not a chat
            completion); None when nothing came back.
        status: The HTTP status, when there was one.
        prompt: The prompt that was sent.
    """

    def __init__(self, message: str, *, url: str, raw_answer: str | None = None, status: int | None = None,
                 prompt: str | None = None):
        super().__init__(message)
        self.url = url
        self.raw_answer = raw_answer
        self.status = status
        self.prompt = prompt


@dataclass(frozen=True)
class OpenAIChatConfig:
    """Where and how to ask the VLM. Build it with `from_env` to read flags and environment."""

    base_url: str = DEFAULT_BASE_URL  # up to and including the API version, e.g. http://host:8000/v1
    model: str = DEFAULT_MODEL
    api_key: str | None = field(default=None, repr=False)  # None: no Authorization header (local servers)
    timeout_s: float = 120.0  # the whole request: connect, send, wait and read
    max_tokens: int = 2048
    temperature: float = 0.0
    include_positions: bool = True  # also list each keypoint's object and 3D position in the prompt
    check_in_sandbox: bool = True  # evaluate the parsed program once in the sandbox (catches run-time errors)

    def __post_init__(self) -> None:
        parts = urllib.parse.urlsplit(self.base_url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"OpenAIChatConfig.base_url: expected an http(s) URL such as {DEFAULT_BASE_URL}, "
                             f"got {self.base_url!r}")
        if not self.model:
            raise ValueError("OpenAIChatConfig.model: expected a model name, got an empty string")
        if not self.timeout_s > 0:
            raise ValueError(f"OpenAIChatConfig.timeout_s: expected > 0 seconds, got {self.timeout_s}")
        if self.max_tokens < 1:
            raise ValueError(f"OpenAIChatConfig.max_tokens: expected >= 1, got {self.max_tokens}")

    @property
    def endpoint(self) -> str:
        """The chat completions URL."""
        return _base(self.base_url) + "/chat/completions"

    @classmethod
    def from_env(
        cls,
        *,
        base_url: str | None = None,
        model: str | None = None,
        api_key: str | None = None,
        timeout_s: float | None = None,
        max_tokens: int | None = None,
        temperature: float | None = None,
        environ: Mapping[str, str] | None = None,
    ) -> "OpenAIChatConfig":
        """A config from flags (the arguments), else the environment, else the defaults.

        Environment: `EMBOALIGN_VLM_BASE_URL`, `EMBOALIGN_VLM_MODEL`, and the key from
        `EMBOALIGN_VLM_API_KEY` or else `OPENAI_API_KEY`.
        """
        env = os.environ if environ is None else environ
        key = api_key if api_key is not None else next((env[k] for k in ENV_API_KEY if env.get(k)), None)
        d = cls()
        return cls(
            base_url=_base(base_url or env.get(ENV_BASE_URL) or d.base_url),
            model=model or env.get(ENV_MODEL) or d.model,
            api_key=key or None,
            timeout_s=d.timeout_s if timeout_s is None else float(timeout_s),
            max_tokens=d.max_tokens if max_tokens is None else int(max_tokens),
            temperature=d.temperature if temperature is None else float(temperature),
        )


def _base(url: str) -> str:
    """The base URL without a trailing slash or a pasted `/chat/completions`."""
    url = url.strip().rstrip("/")
    return url[: -len("/chat/completions")] if url.endswith("/chat/completions") else url


def encode_png_data_url(rgb: np.ndarray) -> str:
    """(H, W, 3) uint8 RGB -> "data:image/png;base64,..."."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"encode_png_data_url: expected an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}.")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("encode_png_data_url: OpenCV could not encode the image as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


# ------------------------------------------------------------------------------------------ client


class OpenAIChatVLM:
    """ConstraintWriter over an OpenAI-compatible chat completions API.

    Args:
        config: The server, model, key and limits.
        sandbox: A `pipeline.constraints.Sandbox` for the evaluation check; a short-lived one is
            started per answer when None.
    """

    def __init__(self, config: OpenAIChatConfig, *, sandbox: Any = None):
        self.config = config
        self._sandbox = sandbox

    @classmethod
    def from_choice(cls, arg: str, *, device: str, config: PipelineConfig) -> "OpenAIChatVLM":
        """`--vlm openai[:MODEL]`: base URL, key and (without MODEL) the model from the environment."""
        return cls(OpenAIChatConfig.from_env(model=arg or None))

    @property
    def name(self) -> str:
        """The backend name recorded in the session: "vlm:<model>"."""
        return f"vlm:{self.config.model}"

    def write(self, observation: Observation, keypoints: Keypoints, ctx: StageContext) -> VlmAnswer:
        """Ask the VLM for a constraint program for `observation.instruction` over `keypoints`.

        Raises:
            VlmError: the server could not be reached, answered an HTTP error or something that is not
                a chat completion, did not answer within `timeout_s`, or its answer has no code block.
        """
        ctx = ctx or StageContext()
        if keypoints.count == 0:
            raise ValueError("OpenAIChatVLM.write: no keypoints; propose keypoints on the observation first")
        cfg = self.config
        url = cfg.endpoint
        prompt = build_prompt(observation.instruction, keypoints, camera_framed=is_camera_framed(observation),
                              include_positions=cfg.include_positions)
        image_url = encode_png_data_url(keypoints.annotated_rgb)
        body = {
            "model": cfg.model,
            "messages": [{"role": "user", "content": [
                {"type": "text", "text": prompt},
                {"type": "image_url", "image_url": {"url": image_url}},
            ]}],
            "temperature": cfg.temperature,
            "max_tokens": cfg.max_tokens,
            "stream": False,
        }
        ctx.check()
        ctx.progress(0.05, f"asking {cfg.model} at {_base(cfg.base_url)}")
        log.info("VLM request: POST %s model=%s image=%dx%d", url, cfg.model,
                 keypoints.annotated_rgb.shape[1], keypoints.annotated_rgb.shape[0])
        t0 = time.monotonic()
        status, data = self._post(url, json.dumps(body).encode("utf-8"), prompt)
        elapsed = time.monotonic() - t0
        ctx.progress(0.8, f"{cfg.model} answered in {elapsed:.1f} s")
        content, reply = self._content(url, data, prompt)
        choice = reply["choices"][0]
        source, notes = extract_program(content)
        if source is None:
            raise VlmError(f"the answer from {url} has no ```python code block (expected the constraint program "
                           f"in one); {len(content)} characters of prose came back", url=url, raw_answer=content,
                           status=status, prompt=prompt)
        finish = choice.get("finish_reason") if isinstance(choice, dict) else None
        if finish == "length":
            notes.append(f"the answer was cut off at max_tokens = {cfg.max_tokens} (finish_reason = length)")
        parse_errors, eval_errors = self._validate(source, keypoints)
        ctx.progress(1.0, "program parsed" + (f" with {len(parse_errors)} problem(s)" if parse_errors else ""))
        metadata = {
            "prompt": prompt,
            "raw_answer": content,
            "model": cfg.model,
            "served_model": reply.get("model"),
            "base_url": _base(cfg.base_url),
            "parse_errors": parse_errors,
            "eval_errors": eval_errors,
            "notes": notes,
            "usage": reply.get("usage"),
            "finish_reason": finish,
            "response_id": reply.get("id"),
            "elapsed_s": round(elapsed, 3),
            "image_sha1": hashlib.sha1(image_url.encode("ascii")).hexdigest(),
            "temperature": cfg.temperature,
            "max_tokens": cfg.max_tokens,
        }
        return VlmAnswer(source=source, metadata=metadata)

    # -------------------------------------------------------------------------------- internals

    def _redact(self, text: str) -> str:
        key = self.config.api_key
        return text.replace(key, "***") if key and len(key) >= 4 else text

    def _opener(self, url: str) -> urllib.request.OpenerDirector:
        host = urllib.parse.urlsplit(url).hostname or ""
        try:
            loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        # A loopback server is never reached through an HTTP(S)_PROXY from the environment.
        return urllib.request.build_opener(urllib.request.ProxyHandler({})) if loopback else urllib.request.build_opener()

    def _post(self, url: str, body: bytes, prompt: str) -> tuple[int, bytes]:
        cfg = self.config
        headers = {"Content-Type": "application/json", "Accept": "application/json", "User-Agent": "emboalign-viz"}
        if cfg.api_key:
            headers["Authorization"] = f"Bearer {cfg.api_key}"
        req = urllib.request.Request(url, data=body, headers=headers, method="POST")
        deadline = time.monotonic() + cfg.timeout_s
        timeout_msg = (f"no answer from {url} within timeout_s = {cfg.timeout_s:g} s (expected a chat completion; "
                       f"raise timeout_s for a slow model)")
        try:
            with self._opener(url).open(req, timeout=cfg.timeout_s) as resp:
                return resp.status, _read_body(resp, deadline, timeout_msg)
        except urllib.error.HTTPError as e:
            try:
                detail = _read_body(e, deadline, timeout_msg).decode("utf-8", "replace")
            except Exception:  # noqa: BLE001 - the status alone is still worth reporting
                detail = ""
            raise VlmError(self._redact(
                f"{url} answered HTTP {e.code} {e.reason} (expected 200 with a chat completion)"
                + (f": {_server_message(detail)}" if detail else "")),
                url=url, raw_answer=self._redact(detail) or None, status=e.code, prompt=prompt) from None
        except TimeoutError:
            raise VlmError(timeout_msg, url=url, prompt=prompt) from None
        except urllib.error.URLError as e:
            if isinstance(e.reason, TimeoutError):
                raise VlmError(timeout_msg, url=url, prompt=prompt) from None
            raise VlmError(self._redact(f"could not reach {url}: {e.reason} (is the server running, and is "
                                        f"base_url right?)"), url=url, prompt=prompt) from None
        except (http.client.HTTPException, OSError) as e:
            raise VlmError(self._redact(f"the connection to {url} failed: {type(e).__name__}: {e}"),
                           url=url, prompt=prompt) from None

    def _content(self, url: str, data: bytes, prompt: str) -> tuple[str, dict]:
        text = data.decode("utf-8", "replace")
        try:
            reply = json.loads(text)
        except ValueError:
            raise VlmError(f"{url} answered with a body that is not JSON (expected a chat completions object): "
                           f"{_snippet(text)}", url=url, raw_answer=text, status=200, prompt=prompt) from None
        if not isinstance(reply, dict):
            raise VlmError(f"{url} answered JSON that is not an object (expected a chat completions object): "
                           f"{_snippet(text)}", url=url, raw_answer=text, status=200, prompt=prompt)
        if "error" in reply and not reply.get("choices"):
            raise VlmError(self._redact(f"{url} answered an error: {_server_message(text)}"), url=url,
                           raw_answer=self._redact(text), status=200, prompt=prompt)
        choices = reply.get("choices")
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            raise VlmError(f"{url} answered without 'choices' (expected choices[0].message.content): {_snippet(text)}",
                           url=url, raw_answer=text, status=200, prompt=prompt)
        message = choices[0].get("message")
        content = message.get("content") if isinstance(message, dict) else None
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str) or not content.strip():
            refusal = message.get("refusal") if isinstance(message, dict) else None
            raise VlmError(f"{url} answered an empty choices[0].message.content (expected the constraint program)"
                           + (f"; refusal: {refusal}" if refusal else ""), url=url, raw_answer=text, status=200,
                           prompt=prompt)
        return content, reply

    def _validate(self, source: str, keypoints: Keypoints) -> tuple[list[str], list[str]]:
        """(problems parse_program finds, run-time errors of one sandbox evaluation)."""
        prog = parse_program(source, origin="vlm", backend=self.name)
        parse_errors = [prog.program_error] if prog.program_error else []
        parse_errors += [f"{c.name}: {c.error}" for c in prog.constraints if c.error]
        eval_errors: list[str] = []
        runnable = [c for c in prog.constraints if not c.error]
        if self.config.check_in_sandbox and runnable and prog.program_error is None:
            report = check_program(source, np.asarray(keypoints.xyz, dtype=np.float64), sandbox=self._sandbox)
            static = {c.name for c in prog.constraints if c.error}
            eval_errors = [r.error for r in report.rows if r.error and r.name not in static]
        return parse_errors, eval_errors


def _read_body(resp: Any, deadline: float, timeout_msg: str) -> bytes:
    """Read a response body to the end, giving up at `deadline` (each read also has the socket timeout)."""
    chunks: list[bytes] = []
    size = 0
    read = getattr(resp, "read1", None) or resp.read
    while True:
        if time.monotonic() > deadline:
            raise TimeoutError(timeout_msg)
        chunk = read(65536)
        if not chunk:
            return b"".join(chunks)
        size += len(chunk)
        if size > MAX_RESPONSE_BYTES:
            raise OSError(f"the response is larger than {MAX_RESPONSE_BYTES // (1024 * 1024)} MiB")
        chunks.append(chunk)


def _snippet(text: str, n: int = 200) -> str:
    text = " ".join(text.split())
    return repr(text[:n] + ("..." if len(text) > n else ""))


def _server_message(text: str) -> str:
    """The `error.message` of an OpenAI-style error body, else the start of the body."""
    try:
        err = json.loads(text).get("error")
        if isinstance(err, dict) and err.get("message"):
            return str(err["message"])
        if isinstance(err, str):
            return err
    except (ValueError, AttributeError):
        pass
    return _snippet(text)
