"""`emboalign-viz report` counts bookmarks per failure mode of their session's current human label."""

from __future__ import annotations

import json

import pytest

from emboalign_viz.report import build_report, report_cli, write_report
from emboalign_viz.store import Annotation, AnnotationStore, SessionStore
from emboalign_viz.store.bookmarks import Bookmark
from pipeline.core.config import PipelineConfig
from tests.annotations.fakes import trials_store  # noqa: F401  (fixture)

ZERO = {"video-generation-quality": 0, "vlm-keypoint-referring": 0, "retargeting-failure": 0, "depth-estimation": 0,
        "other": 0, "unlabelled": 0, "success": 0}


@pytest.fixture(scope="module")
def bookmarked(trials_store):  # noqa: F811
    """The fake trials (see fakes.trials_store) plus s9 (pour, alice: failure, no mode) and bookmarks:

    s1 (video, 2 annotators) 3: alice 2, bob 1 · s2 (no label) 1: bob · s3 (alice: success) 1: bob
    s5 (vlm) 2: alice · s6 (neither executed nor labelled) 1: carol · s8 (tie -> depth) 1: alice
    s9 (failure without a mode) 1: alice · b1 (benchmark) 2: alice · a session not in the store 1: alice
    """
    root, ids = trials_store
    s9 = SessionStore(root).create(PipelineConfig(task="pour", seed=99), "pour it", task="pour")
    ids = {**ids, "s9": s9.session_id}
    ann = AnnotationStore(root)
    ann.add(Annotation(ids["s9"], "alice", "failure", None))
    for name, author in [("s1", "alice"), ("s1", "alice"), ("s1", "bob"), ("s2", "bob"), ("s3", "bob"),
                         ("s5", "alice"), ("s5", "alice"), ("s6", "carol"), ("s8", "alice"), ("s9", "alice"),
                         ("b1", "alice"), ("b1", "alice")]:
        ann.add_bookmark(Bookmark(ids[name], author, rollout=1, frame=4, note=f"{name} by {author}"))
    ann.add_bookmark(Bookmark("20250101-000000-gone-s0-0000", "alice", frame=2))
    return root, ids


def test_bookmarks_are_counted_per_failure_mode_of_the_label(bookmarked):
    root, ids = bookmarked
    b = build_report(root).bookmarks
    assert b.counts == {**ZERO, "video-generation-quality": 3, "vlm-keypoint-referring": 2, "depth-estimation": 1,
                        "unlabelled": 3, "success": 1}
    assert b.sessions == {**ZERO, "video-generation-quality": 1, "vlm-keypoint-referring": 1, "depth-estimation": 1,
                          "unlabelled": 3, "success": 1}
    assert b.total == 10
    assert b.by_session == dict(sorted({ids["s1"]: 3, ids["s2"]: 1, ids["s3"]: 1, ids["s5"]: 2, ids["s6"]: 1,
                                        ids["s8"]: 1, ids["s9"]: 1}.items()))
    assert b.left_out == 3  # b1's two (benchmark sessions are reported apart) and the missing session's one
    assert any("bookmarks of 1 session(s) not in the store" in p and "gone" in p for p in build_report(root).problems)


def test_bookmark_counts_follow_the_report_filters(bookmarked):
    root, ids = bookmarked
    merged = build_report(root, include_benchmark=True).bookmarks
    assert merged.counts["unlabelled"] == 5 and merged.total == 12 and merged.left_out == 1
    # --author bob: only bob's bookmarks, only the sessions bob labelled (s1: bob says video, s8: bob says depth).
    bob = build_report(root, authors=["bob"]).bookmarks
    assert bob.counts == {**ZERO, "video-generation-quality": 1} and bob.by_session == {ids["s1"]: 1}
    assert bob.left_out == 2  # bob's bookmarks of s2 and s3, sessions he did not label
    press = build_report(root, tasks=["press"]).bookmarks
    assert press.counts == {**ZERO, "depth-estimation": 1, "success": 1} and press.left_out == 11


def test_bookmarks_in_the_json_and_markdown(bookmarked, tmp_path):
    root, ids = bookmarked
    write_report(build_report(root), tmp_path / "out")
    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    assert doc["bookmarks"]["total"] == 10 and doc["bookmarks"]["left_out"] == 3
    assert doc["bookmarks"]["counts"]["video-generation-quality"] == 3 and doc["bookmarks"]["counts"]["success"] == 1
    assert doc["bookmarks"]["by_session"][ids["s5"]] == 2
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Bookmarks per failure mode (10 bookmark(s))" in md
    assert "| Video generation quality | 3 | 1 |" in md and "| VLM keypoint referring | 2 | 1 |" in md
    assert "| Unlabelled | 3 | 3 |" in md and "| None (labelled a success) | 1 | 1 |" in md
    assert "| Retargeting failure | 0 | 0 |" in md and "| **All bookmarks** | **10** | 7 |" in md
    assert "3 bookmark(s) of sessions outside this report are not counted" in md
    out, err = [], []
    assert report_cli(root, tmp_path / "r", json_out=True, write=out.append, write_err=err.append) == 0
    assert json.loads(out[-1])["bookmarks"]["counts"]["unlabelled"] == 3
    assert "bookmarks: 10; Video generation quality 3;" in "\n".join(out)


def test_a_store_without_bookmarks_counts_zero(tmp_path):
    store = SessionStore(tmp_path)
    s = store.create(PipelineConfig(task="stack"), "stack it", task="stack")
    AnnotationStore(tmp_path).add(Annotation(s.session_id, "alice", "failure", "other"))
    r = build_report(tmp_path)
    assert r.bookmarks.counts == ZERO and r.bookmarks.total == 0 and r.bookmarks.left_out == 0
    assert "## Bookmarks per failure mode (0 bookmark(s))" in write_report_md(r, tmp_path / "out")


def write_report_md(report, out) -> str:
    write_report(report, out)
    return (out / "report.md").read_text()
