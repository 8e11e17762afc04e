"""The browser app (viser): one store per open session, panels per browser.

- `state`: `AppState`, the store of the open session (its Trial, the worker thread, per-browser state).
- `restore`: a stored session rebuilt as a Trial (`trial_from_session`), its stale stages, its camera.
- `opening`: the `AppState` of a stored session (`open_state`) or of a new demo session (`demo_state`).
- `program_edits`: constraint-program / eps / lambda edits, applied on the worker as new versions.
- `server`: the `App` and one `ClientView` per browser, composed from `panels/` (one per tab).
- `picker`: the session picker of `emboalign-viz app`.
- `launch`: what `emboalign-viz demo | open | app` call: start viser, serve, print the URL.
- `robot_link`, `robot_view`, `image_pick`: the robot controller link, drawing the arm, picking pixels.

Importing this package loads nothing; `server`, `picker`, `launch` and `panels` load viser.
"""
