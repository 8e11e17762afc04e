"""The annotate panel on a real headless ViserServer and a real SQLite file (no browser)."""

from __future__ import annotations

from emboalign_viz.app.server import ClientView
from emboalign_viz.store.annotations import Annotation, AnnotationStore
from emboalign_viz.store.sessions import SessionStore
from tests.app.synthetic_trial import SyntheticTrial


def click(button) -> None:
    button.value = True


def second_view(app, client_id: int = -2) -> ClientView:
    """Another view on the same app, standing in for a second browser."""
    view = ClientView(app, app.server, client_id)
    app.views[client_id] = view
    return view


def fill(panel, author: str, outcome: str = "failure", mode: str | None = "Depth estimation", note: str = "") -> None:
    panel.author.value = author
    panel.outcome.value = outcome
    if mode is not None:
        panel.mode.value = mode
    panel.note.value = note


def test_label_is_saved_at_once_and_every_view_shows_it(make_app, tmp_path):
    app = make_app()
    state = app.state
    state.submit("all")
    assert state.wait_idle(30)
    v1 = app.view_for_server()
    v2 = second_view(app)
    assert "no labels yet" in v1.annotate.table.content
    # The label concerns this browser's rollout and frame unless told otherwise.
    v1.select_rollout(0)
    v1.time.set_frame(3)
    v2.time.set_frame(5)
    assert v1.annotate.rollout.value == 0 and v1.annotate.frame.value == 3
    fill(v1.annotate, "alice", note="depth of the lid is off by 2 cm")
    click(v1.annotate.save_button)
    store = AnnotationStore(tmp_path / "store")
    assert store.path.exists()
    cur = store.current(state.session.session_id)
    a = cur["alice"]
    assert (a.outcome, a.failure_mode, a.rollout, a.frame) == ("failure", "depth-estimation", 0, 3)
    version = state.session.latest_record("constraints", "done").version
    assert a.note == "depth of the lid is off by 2 cm" and a.constraint_version == version
    assert a.params and not AnnotationStore.is_outdated(a, version, state.trial.config)
    for view in (v1, v2):  # the other browser's panel redrew at once
        assert "| **alice** | failure | Depth estimation | 0 | 3 |" in view.annotate.table.content
    # A second annotator keeps their own label beside the first; the other view's frame is its own.
    fill(v2.annotate, "bob", outcome="success", mode="Other")
    click(v2.annotate.save_button)
    b = store.current(state.session.session_id)["bob"]
    assert b.failure_mode is None and b.frame == 5 and b.rollout == state.default_rollout()
    for view in (v1, v2):
        assert "**alice**" in view.annotate.table.content and "| **bob** | success |" in view.annotate.table.content
    # Relabelling keeps the history; the table shows the newest label per author.
    fill(v1.annotate, "alice", mode="Retargeting failure")
    click(v1.annotate.save_button)
    assert "Retargeting failure" in v2.annotate.table.content and "Depth estimation" not in v2.annotate.table.content
    assert "3 label(s) in the history" in v2.annotate.history.content
    # A fresh view (a reload) reads them back from the file.
    v3 = second_view(app, -3)
    assert "**alice**" in v3.annotate.table.content and "**bob**" in v3.annotate.table.content


def test_rollout_and_frame_typed_by_hand(make_app, tmp_path):
    app = make_app()
    view = app.view_for_server()
    panel = view.annotate
    panel.follow.value = False
    assert not panel.rollout.disabled
    panel.rollout.value, panel.frame.value = -1, 7
    fill(panel, "carol", mode=None)
    click(panel.save_button)
    a = AnnotationStore(tmp_path / "store").current(app.state.session.session_id)["carol"]
    assert a.rollout is None and a.frame == 7 and a.failure_mode is None


def test_bad_label_says_which_field(make_app, tmp_path):
    app = make_app()
    panel = app.view_for_server().annotate
    fill(panel, "   ")
    click(panel.save_button)
    assert "author" in panel.message.content
    assert not (tmp_path / "store" / "annotations.sqlite").exists()


def test_label_against_an_older_constraint_version_is_marked(make_app, tmp_path):
    app = make_app()
    state = app.state
    state.submit("all")
    assert state.wait_idle(30)
    sid = state.session.session_id
    version = state.session.latest_record("constraints", "done").version
    store = AnnotationStore(tmp_path / "store")
    store.add(Annotation(sid, "old-timer", "failure", "other", constraint_version=version + 1,
                         params=state.trial.config.to_dict()))
    store.add(Annotation(sid, "tuner", "failure", "other", constraint_version=version,
                         params={**state.trial.config.to_dict(), "eps": 123.0}))
    store.add(Annotation(sid, "current", "success", constraint_version=version, params=state.trial.config.to_dict()))
    view = app.view_for_server()
    table = view.annotate.table.content
    row = {line.split("|")[1].strip(" *"): line for line in table.splitlines()[2:]}
    assert "⚠" in row["old-timer"] and "older constraints" in row["old-timer"]
    assert "⚠" in row["tuner"] and "other parameters" in row["tuner"]
    assert "⚠" not in row["current"]


def test_earlier_notes_and_modes_are_suggested(make_app, tmp_path):
    app = make_app()
    sid = app.state.session.session_id
    store = AnnotationStore(tmp_path / "store")
    store.add(Annotation("another-session", "dana", "failure", "vlm-keypoint-referring", note="labels 3 and 4 overlap"))
    store.add(Annotation("another-session-2", "dana", "failure", "vlm-keypoint-referring", note="wrong block picked"))
    store.add(Annotation("another-session-3", "erin", "failure", "depth-estimation", note="lid depth off"))
    panel = app.view_for_server().annotate
    assert panel.note_pick.options[1:] == ("lid depth off", "wrong block picked", "labels 3 and 4 overlap")
    assert panel.mode.options[1] == "VLM keypoint referring"  # most used first
    panel.author.value = "erin"  # an author's own history first
    assert panel.note_pick.options[1:] == ("lid depth off",) and panel.mode.options[1] == "Depth estimation"
    panel.author.value = "dana"
    panel.note_pick.value = "wrong block picked"
    assert panel.note.value == "wrong block picked"
    click(panel.save_button)
    assert store.current(sid)["dana"].note == "wrong block picked"


def test_next_unannotated_opens_the_next_session_without_a_label(make_app, tmp_path):
    app = make_app()
    store_root = tmp_path / "store"
    first = app.state.session.session_id
    sessions = SessionStore(store_root)
    made = [sessions.create(SyntheticTrial().config, "synthetic", task="stack") for _ in range(2)]
    order = [r.session_id for r in sessions.list()]
    ann = AnnotationStore(store_root)
    labelled = made[0].session_id
    ann.add(Annotation(labelled, "alice", "success"))
    panel = app.view_for_server().annotate
    panel.author.value = "alice"
    expected = ann.next_unannotated(order, after=first)
    assert expected not in (first, labelled)
    click(panel.next_button)
    assert app.state.session.session_id == expected
    # The app switched: a new view shows the new session; from there, next wraps to the first one.
    view = app.view_for_server()
    assert expected in view.annotate.header.content
    fill(view.annotate, "alice", outcome="success", mode=None)
    click(view.annotate.save_button)
    click(view.annotate.next_button)
    assert app.state.session.session_id == first
    view = app.view_for_server()
    fill(view.annotate, "alice", outcome="success", mode=None)
    click(view.annotate.save_button)
    click(view.annotate.next_button)
    assert app.state.session.session_id == first
    assert "every other session in the store has a label" in view.annotate.next_text.content


def test_verdicts_are_shown_with_their_source(make_app):
    app = make_app()
    state = app.state
    view = app.view_for_server()
    assert "no verdict yet" in view.annotate.verdicts.content
    state.submit("all")
    assert state.wait_idle(30)
    text = view.annotate.verdicts.content
    assert "**Verdict: success (kinematic sim, latest)**" in text and "| kinematic sim | success | on top |" in text
    fill(view.annotate, "alice", mode="Other")
    click(view.annotate.save_button)
    text = view.annotate.verdicts.content
    assert "**Verdict: failure (human, majority of 1)**" in text  # a human label counts over the machine's
    assert "| human (alice) | failure | Other |" in text and "| kinematic sim | success |" in text
