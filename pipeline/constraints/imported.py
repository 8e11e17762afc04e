"""A VLM's answer written elsewhere as the constraints stage's writer: `ImportedAnswer`, "import:vlm-answer".

The file holds the model's full reply as text (or the chat-completions JSON body it came in, whose
``choices[0].message.content`` is taken). The program is taken from it exactly as the real VLM
backend (`pipeline.constraints.openai`) takes it: the ```python blocks joined
(`pipeline.constraints.prompt.extract_program`), then `parse_program`; an answer without any code
block is taken whole as the program (a reply of bare code). An answer that gives no usable program (no
code, a syntax error, no constraint function) is refused with a `SceneImportError` naming the file; a
constraint that fails to compile is kept and marked, as for the real VLM, so that it can be reviewed and
edited. No request is made: the metadata keeps the raw answer (the session stores it as
``vlm/vN/raw_answer.txt``), where it came from and what parsing found.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from pipeline.constraints.base import VlmAnswer
from pipeline.constraints.parse import parse_program
from pipeline.constraints.prompt import extract_program
from pipeline.core.context import StageContext
from pipeline.core.types import Keypoints, Observation
from pipeline.observation.files import SceneImportError

NAME = "import:vlm-answer"
FIELD = "vlm answer"


def answer_content(raw: str) -> str:
    """The reply text of an answer file: the text itself, or a chat completion body's message content."""
    stripped = raw.lstrip()
    if stripped.startswith("{"):
        try:
            body = json.loads(stripped)
        except ValueError:
            return raw
        try:
            content = body["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            return raw
        if isinstance(content, list):  # content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        return content if isinstance(content, str) else raw
    return raw


def answer_source(content: str) -> tuple[str, list[str]]:
    """(the program source, notes): the answer's code blocks as the VLM backend takes them, else all of it."""
    source, notes = extract_program(content)
    if source is None:
        return content.strip() + "\n", notes + ["the answer has no code block: the whole answer was taken as the program"]
    return source, notes


@dataclass(frozen=True)
class ImportedAnswer:
    """The constraints stage's writer from a VLM answer written elsewhere.

    Args:
        raw_answer: the file's text, as it was.
        file: where it was imported from (for the record; the session keeps its own copy).
    """

    raw_answer: str
    file: str = ""
    name: str = NAME

    def write(self, observation: Observation, keypoints: Keypoints, ctx: StageContext) -> VlmAnswer:
        """The program of the imported answer (the same whatever the keypoints: nothing is asked)."""
        content = answer_content(self.raw_answer)
        source, notes = answer_source(content)
        prog = parse_program(source, origin="vlm", backend=self.name)
        parse_errors = [prog.program_error] if prog.program_error else []
        parse_errors += [f"{c.name}: {c.error}" for c in prog.constraints if c.error]
        ctx.progress(1.0, "imported answer parsed" + (f" with {len(parse_errors)} problem(s)" if parse_errors else ""))
        return VlmAnswer(source=source, metadata={
            "raw_answer": self.raw_answer,
            "answer_file": self.file,
            "model": None,
            "parse_errors": parse_errors,
            "notes": ["imported: the answer was written elsewhere, no request was made"] + notes,
        })


def load_answer(path: str | Path) -> ImportedAnswer:
    """Read a VLM answer file and check that it gives a program.

    Raises:
        SceneImportError naming the file: unreadable, empty, no program, or a program that does not parse.
    """
    file = Path(path)
    try:
        raw = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneImportError(file, FIELD, "no such file (expected the VLM's reply as text)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneImportError(file, FIELD, f"unreadable as UTF-8 text ({e})") from None
    content = answer_content(raw)
    if not content.strip():
        raise SceneImportError(file, FIELD, "empty (expected the VLM's reply holding the constraint program)")
    source, _ = answer_source(content)
    prog = parse_program(source, origin="vlm", backend=NAME)
    if prog.program_error:
        fenced = extract_program(content)[0] is not None
        raise SceneImportError(file, FIELD, ("the program in its code block" if fenced else
                                             "no ```python code block, and the whole answer as a program")
                               + f": {prog.program_error}")
    return ImportedAnswer(raw_answer=raw, file=str(file.resolve()))
