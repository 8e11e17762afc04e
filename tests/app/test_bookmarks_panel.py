"""The Annotate tab's bookmarks on a real headless ViserServer and a real SQLite file (no browser)."""

from __future__ import annotations

from emboalign_viz.app.panels.bookmarks import NONE, bookmark_option
from emboalign_viz.store.annotations import AnnotationStore
from emboalign_viz.store.bookmarks import Bookmark
from tests.app.test_annotate_panel import click, second_view


def _ran(make_app):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    return app


def _pick(panel, bookmark_id: int) -> None:
    panel.pick.value = next(o for o in panel.pick.options if o.startswith(f"#{bookmark_id} "))


def test_bookmark_this_moment_then_go_there_from_another_browser(make_app, tmp_path):
    app = _ran(make_app)
    state = app.state
    sid = state.session.session_id
    v1, v2 = app.view_for_server(), second_view(app)
    assert "no bookmarks yet" in v1.annotate.bookmarks.table.content
    assert v1.annotate.bookmarks.go_button.disabled
    v1.select_rollout(1)
    v1.time.set_frame(4)
    assert v1.annotate.bookmarks.moment.content == "This moment: rollout **1**, frame **4**"
    v1.annotate.author.value = "alice"
    v1.annotate.bookmarks.note.value = "  the lid sinks into the table "
    click(v1.annotate.bookmarks.add_button)
    rows = AnnotationStore(tmp_path / "store").bookmarks(sid)
    assert len(rows) == 1
    b = rows[0]
    version = state.session.latest_record("constraints", "done").version
    assert (b.session_id, b.author, b.rollout, b.frame, b.note, b.constraint_version) == (
        sid, "alice", 1, 4, "the lid sinks into the table", version)
    assert v1.annotate.bookmarks.note.value == ""  # ready for the next one
    for view in (v1, v2):  # every browser's list redrew at once
        assert f"| {b.id} | **alice** | 1 | 4 | the lid sinks into the table |" in view.annotate.bookmarks.table.content
        assert view.annotate.bookmarks.pick.options == (NONE, bookmark_option(b))
    # The other browser (default rollout 2, frame 0) goes there: its rollout selection and time slider move.
    assert (state.selected_rollout(v2.client_id), state.client(v2.client_id).frame) == (2, 0)
    _pick(v2.annotate.bookmarks, b.id)
    assert not v2.annotate.bookmarks.go_button.disabled
    click(v2.annotate.bookmarks.go_button)
    assert (state.selected_rollout(v2.client_id), state.client(v2.client_id).frame) == (1, 4)
    assert v2.time.slider.value == 4 and v2.annotate.rollout.value == 1 and v2.annotate.frame.value == 4
    assert "rollout 1, t = 4" in v2.rollouts.frame_image.label  # the selected rollout's frame is redrawn
    assert f"at bookmark #{b.id}" in v2.annotate.bookmarks.message.content
    # The first browser was not moved by the second one's jump.
    v1.select_rollout(0)
    v1.time.set_frame(1)
    click(v2.annotate.bookmarks.go_button)
    assert (state.selected_rollout(v1.client_id), state.client(v1.client_id).frame) == (0, 1)
    # A fresh view (a reload) reads the bookmark back from the file.
    v3 = second_view(app, -3)
    assert f"| {b.id} | **alice** | 1 | 4 |" in v3.annotate.bookmarks.table.content


def test_several_bookmarks_oldest_first_and_go_pauses_playback(make_app, tmp_path):
    app = _ran(make_app)
    state = app.state
    view = app.view_for_server()
    panel = view.annotate.bookmarks
    view.annotate.author.value = "bob"
    ids = []
    for rollout, frame in ((0, 5), (2, 2), (1, 0)):
        view.select_rollout(rollout)
        view.time.set_frame(frame)
        panel.note.value = f"r{rollout} f{frame}"
        ids.append(panel.add())
    assert ids == sorted(ids) and None not in ids
    lines = panel.table.content.splitlines()[2:]
    assert [line.split("|")[5].strip() for line in lines] == ["r0 f5", "r2 f2", "r1 f0"]
    view.time.toggle_play()
    assert state.client(view.client_id).playing
    assert panel.go(ids[0])
    cs = state.client(view.client_id)
    assert not cs.playing and view.time.play_button.label == "Play"
    assert (state.selected_rollout(view.client_id), cs.frame) == (0, 5)


def test_a_bookmark_out_of_range_gets_a_message_not_an_exception(make_app, tmp_path):
    app = _ran(make_app)
    state = app.state
    sid = state.session.session_id
    store = AnnotationStore(tmp_path / "store")
    far_rollout = store.add_bookmark(Bookmark(sid, "carol", rollout=99, frame=1))
    far_frame = store.add_bookmark(Bookmark(sid, "carol", rollout=0, frame=500))
    frame_only = store.add_bookmark(Bookmark(sid, "carol", rollout=None, frame=3))
    view = app.view_for_server()
    panel = view.annotate.bookmarks
    view.select_rollout(2)
    view.time.set_frame(2)
    _pick(panel, far_rollout)
    click(panel.go_button)
    assert f"bookmark #{far_rollout}: rollout 99 is not in this session (it has rollouts 0 to 2)" in panel.message.content
    _pick(panel, far_frame)
    click(panel.go_button)
    assert f"bookmark #{far_frame}: frame 500 is not in this session (it has frames 0 to 5)" in panel.message.content
    assert (state.selected_rollout(view.client_id), state.client(view.client_id).frame) == (2, 2)  # not moved
    assert state.last_error is None
    # A bookmark without a rollout moves the time slider only.
    assert panel.go(frame_only)
    assert (state.selected_rollout(view.client_id), state.client(view.client_id).frame) == (2, 3)
    assert not panel.go(12345) and "no bookmark #12345" in panel.message.content


def test_a_session_without_rollouts_refuses_a_rollout_bookmark(make_app, tmp_path):
    app = make_app()  # nothing run yet: no rollouts
    sid = app.state.session.session_id
    bid = AnnotationStore(tmp_path / "store").add_bookmark(Bookmark(sid, "dana", rollout=1, frame=2))
    panel = app.view_for_server().annotate.bookmarks
    assert not panel.go(bid)
    assert "rollout 1 is not in this session (it has no rollouts now" in panel.message.content


def test_a_bookmark_needs_an_author(make_app, tmp_path):
    app = _ran(make_app)
    panel = app.view_for_server().annotate.bookmarks
    panel.note.value = "who am I"
    click(panel.add_button)
    assert "author" in panel.message.content and "Author above" in panel.message.content
    assert panel.note.value == "who am I"  # kept, so nothing typed is lost
    assert AnnotationStore(tmp_path / "store").bookmarks(app.state.session.session_id) == []
