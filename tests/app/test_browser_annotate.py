"""Annotating in a real headless Chromium: a label survives a reload; two pages share the session data."""

from __future__ import annotations

import time

import pytest

from emboalign_viz.store.annotations import AnnotationStore
from tests.app.synthetic_trial import open_page, type_into, wait_for

pytestmark = pytest.mark.browser


def _open_tab(page, name: str) -> None:
    page.get_by_role("tab", name=name).first.click()
    time.sleep(0.3)


def test_label_survives_a_reload_and_two_pages_share_it(make_app, browser_context_factory, artifacts, tmp_path):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    sid = app.state.session.session_id
    ctx = browser_context_factory()
    p1 = open_page(ctx, app.url)
    assert wait_for(lambda: len(app.views) == 1, 10)
    v1 = next(iter(app.views.values()))
    v1.select_rollout(0)
    v1.time.set_frame(2)
    _open_tab(p1, "Annotate")
    type_into(p1, "Author", "alice")
    type_into(p1, "Note", "the lid sinks into the table")
    assert wait_for(lambda: v1.annotate.author.value == "alice" and v1.annotate.note.value.startswith("the lid"), 5)
    p1.get_by_role("button", name="Save label").first.click()
    store = AnnotationStore(tmp_path / "store")
    assert wait_for(lambda: "alice" in store.current(sid), 10)
    a = store.current(sid)["alice"]
    assert (a.outcome, a.rollout, a.frame, a.note) == ("failure", 0, 2, "the lid sinks into the table")
    p1.get_by_text("the lid sinks into the table").first.wait_for(timeout=5_000)
    p1.screenshot(path=str(artifacts / "annotate-saved.png"))

    # A reload is a new browser session: the label comes back from the SQLite file.
    p1.reload()
    p1.get_by_role("button", name="Next step").first.wait_for(timeout=20_000)
    assert wait_for(lambda: len(app.views) == 1 and v1.client_id not in app.views, 10)
    _open_tab(p1, "Annotate")
    p1.get_by_text("the lid sinks into the table").first.wait_for(timeout=5_000)

    # A second page at once: the same session and labels, its own selection and frame.
    p2 = open_page(ctx, app.url)
    assert wait_for(lambda: len(app.views) == 2, 10)
    v1, v2 = sorted(app.views.values(), key=lambda v: v.client_id)
    v1.time.set_frame(4)
    v1.select_rollout(1)
    v2.time.set_frame(1)
    v2.select_rollout(0)
    _open_tab(p2, "Annotate")
    p2.get_by_text("the lid sinks into the table").first.wait_for(timeout=5_000)
    type_into(p2, "Author", "bob")
    assert wait_for(lambda: v2.annotate.author.value == "bob", 5)
    p2.get_by_role("button", name="Save label").first.click()
    assert wait_for(lambda: "bob" in store.current(sid), 10)
    b = store.current(sid)["bob"]
    assert (b.rollout, b.frame) == (0, 1)
    assert app.state.client(v1.client_id).frame == 4 and app.state.selected_rollout(v1.client_id) == 1
    assert v1.annotate.author.value == ""  # the author is per browser
    # Page 1 shows bob's label without a reload.
    p1.get_by_text("bob").first.wait_for(timeout=5_000)
    for p in (p1, p2):
        assert sid in p.content()
    time.sleep(0.5)
    p1.screenshot(path=str(artifacts / "annotate-page1.png"))
    p2.screenshot(path=str(artifacts / "annotate-page2.png"))
    _open_tab(p2, "Keypoints")
    time.sleep(0.5)
    p2.screenshot(path=str(artifacts / "keypoints-tab.png"))


def _choose(page, label: str, option_prefix: str) -> None:
    # A viser dropdown is a Mantine Select: open it from the input beside its label, click the option.
    box = page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class, 'mantine-Flex-root')]"
                       "[1]//input").filter(visible=True).first
    box.wait_for(timeout=5_000)
    box.click()
    page.get_by_role("option").filter(has_text=option_prefix).first.click()


def test_bookmark_a_moment_and_go_back_to_it(make_app, browser_context_factory, artifacts, tmp_path):
    app = make_app()
    app.state.submit("all")
    assert app.state.wait_idle(30)
    state = app.state
    sid = state.session.session_id
    page = open_page(browser_context_factory(), app.url)
    assert wait_for(lambda: len(app.views) == 1, 10)
    view = next(iter(app.views.values()))
    view.select_rollout(1)
    view.time.set_frame(4)
    _open_tab(page, "Annotate")
    page.get_by_text("This moment: rollout 1, frame 4").first.wait_for(timeout=5_000)
    type_into(page, "Author", "alice")
    type_into(page, "Bookmark note", "the block starts to melt")
    assert wait_for(lambda: view.annotate.bookmarks.note.value == "the block starts to melt", 5)
    page.get_by_role("button", name="Bookmark this moment").first.click()
    store = AnnotationStore(tmp_path / "store")
    assert wait_for(lambda: len(store.bookmarks(sid)) == 1, 10)
    b = store.bookmarks(sid)[0]
    assert (b.author, b.rollout, b.frame, b.note) == ("alice", 1, 4, "the block starts to melt")
    page.get_by_text("the block starts to melt").first.wait_for(timeout=5_000)  # listed on the page
    # Somewhere else, then back through the bookmark: the rollout selection and the time slider follow.
    view.select_rollout(0)
    view.time.set_frame(0)
    page.get_by_text("This moment: rollout 0, frame 0").first.wait_for(timeout=5_000)
    _choose(page, "Go to bookmark", f"#{b.id} ")
    assert wait_for(lambda: not view.annotate.bookmarks.go_button.disabled, 5)
    page.get_by_role("button", name="Go", exact=True).first.click()
    assert wait_for(lambda: state.client(view.client_id).frame == 4 and state.selected_rollout(view.client_id) == 1, 10)
    page.get_by_text("This moment: rollout 1, frame 4").first.wait_for(timeout=5_000)
    page.get_by_text(f"at bookmark #{b.id}").first.wait_for(timeout=5_000)
    slider = page.locator("xpath=//label[normalize-space()='Frame']/ancestor::div[contains(@class, "
                          "'mantine-Flex-root')][1]//*[@role='slider']").first
    assert wait_for(lambda: slider.get_attribute("aria-valuenow") == "4", 5)  # the page's time slider moved
    time.sleep(0.3)
    page.screenshot(path=str(artifacts / "annotate-bookmark.png"))
