"""`emboalign-viz bench viewer`: how fast the app answers an edit and follows the time slider.

(a) From "Apply" of a constraint edit to the updated costs shown in the browser, for N rollouts, all
    lifted (the re-optimization that follows is not counted): a real headless Chromium page clicks
    Apply and a MutationObserver in the page stops the clock when the new version's cost table is in
    the DOM. Target: at most 150 ms.
(b) Moving the time slider: the page steps the frame with the arrow-key shortcut and waits until the
    scene shows the new frame (this browser's gripper frame has moved in three.js), with the full
    observation cloud loaded and every overlay following. Target: 20 frames per second or more.

Times come from one run; the server-side part of (a) (Apply received -> selection re-run -> costs
queued) is reported next to the browser time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, TextIO

from emboalign_viz.app.opening import demo_state
from pipeline.core.config import PipelineConfig

TARGET_APPLY_MS = 150.0
TARGET_FPS = 20.0
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]

_APPLY_JS = """
async ([marker, timeoutMs]) => {
  const button = [...document.querySelectorAll('button')].find(b => b.textContent.trim() === 'Apply');
  if (!button) return -1;
  const seen = () => document.body.textContent.includes(marker);
  const t0 = performance.now();
  const done = new Promise(resolve => {
    const obs = new MutationObserver(() => { if (seen()) { obs.disconnect(); resolve(performance.now() - t0); } });
    obs.observe(document.body, {subtree: true, childList: true, characterData: true});
    setTimeout(() => { obs.disconnect(); resolve(-2); }, timeoutMs);
  });
  button.click();
  return await done;
}
"""

_STEP_JS = """
async ([name, steps, timeoutMs]) => {
  const node = () => {
    const m = window.__viserMutable; if (!m || !m.nodeRefFromName) return null;
    const r = m.nodeRefFromName[name]; if (!r) return null;
    return r.current !== undefined ? r.current : r;
  };
  // What the node shows: every descendant's position and its geometry's first vertex.
  const pos = () => {
    const n = node(); if (!n || !n.traverse) return null;
    const parts = [];
    n.traverse(o => {
      parts.push(o.position ? o.position.toArray().join(',') : '');
      const a = o.geometry && o.geometry.attributes && o.geometry.attributes.position;
      if (a) parts.push(o.geometry.uuid + ':' + Array.from(a.array.slice(0, 3)).join(','));
    });
    return parts.join(';');
  };
  if (pos() === null) return {error: 'no scene node ' + name};
  const canvas = document.querySelector('canvas');
  const key = (k) => { for (const type of ['keydown', 'keyup']) {
      const ev = new KeyboardEvent(type, {key: k, code: k, bubbles: true});
      (document.activeElement || document.body).dispatchEvent(ev);
  } };
  const frame = () => new Promise(r => requestAnimationFrame(r));
  const times = [];
  const t0 = performance.now();
  for (let i = 0; i < steps; i++) {
    const before = pos();
    const s = performance.now();
    key('ArrowRight');
    while (pos() === before) {
      await frame();
      if (performance.now() - s > timeoutMs) return {error: 'scene did not follow at step ' + i, times};
    }
    await frame();  // the moved node has been drawn
    times.push(performance.now() - s);
  }
  return {times, total: performance.now() - t0};
}
"""


# Wait until the page has drawn everything queued (the previous edit's re-optimization included):
# `quiet` animation frames in a row that each came within 40 ms of the last.
_IDLE_JS = """
async ([quiet, timeoutMs]) => {
  const t0 = performance.now(); let last = performance.now(); let n = 0;
  while (n < quiet) {
    await new Promise(r => requestAnimationFrame(r));
    const now = performance.now(); n = (now - last < 40) ? n + 1 : 0; last = now;
    if (now - t0 > timeoutMs) return -1;
  }
  return performance.now() - t0;
}
"""

# The page's own ceiling: frames per second it draws with nothing changing but forced re-renders.
_RENDER_CEILING_JS = """
async () => {
  const m = window.__viserMutable; let n = 0; const t0 = performance.now();
  while (performance.now() - t0 < 2000) {
    if (m && m.requestRender) m.requestRender();
    await new Promise(r => requestAnimationFrame(r)); n++;
  }
  return n / ((performance.now() - t0) / 1000);
}
"""


def _chromium() -> str:
    for c in ("/usr/bin/chromium", "/usr/bin/chromium-browser"):
        if Path(c).exists():
            return c
    found = shutil.which("chromium")
    if found is None:
        raise RuntimeError("bench viewer needs Chromium: apt-get install -y chromium (and pip install playwright)")
    return found


def _tweak(source: str, i: int) -> str:
    """The program with its first decimal threshold nudged: a real edit, a new version each time."""
    m = re.search(r"- (0\.\d+)\b", source)
    if m is None:
        return source + f"\n# edit {i}\n"
    value = float(m.group(1)) * (1.0 + 0.01 * ((i % 2) * 2 - 1))
    return source[:m.start(1)] + f"{value:.6f}" + source[m.end(1):]


def bench_viewer(n_rollouts: int = 16, n_frames: int = 48, *, repeats: int = 5, steps: int = 40,
                 task: str = "stack", seed: int = 0, store: Path | None = None,
                 out: TextIO | bool | None = None) -> dict[str, Any]:
    """Run both measurements once and return (and print) the numbers.

    Args:
        n_rollouts: N (16 in the issue's target).
        n_frames: T of every rollout.
        repeats: how many edits are applied (each timed).
        steps: how many time-slider steps are timed.
        task, seed: the embedded tabletop scene.
        store: where the bench session goes (a temporary folder by default).
        out: where the lines go: stdout by default (None); False prints nothing.
    """
    import viser  # heavy: viser, playwright and the app load only when the benchmark runs
    from playwright.sync_api import sync_playwright

    from emboalign_viz.app.server import serve  # heavy: loads viser

    out = sys.stdout if out is None else out
    tmp = None
    if store is None:
        tmp = tempfile.TemporaryDirectory(prefix="emboalign-bench-viewer-")
        store = Path(tmp.name)
    cfg = PipelineConfig(task=task, seed=seed, n_rollouts=n_rollouts, n_frames=n_frames, lift_all=True)
    t_setup = time.perf_counter()
    state = demo_state(store=store, config=cfg)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = serve(state, server, url=f"http://127.0.0.1:{server.get_port()}")
    result: dict[str, Any] = {"n_rollouts": n_rollouts, "n_frames": n_frames, "task": task, "seed": seed}
    try:
        state.submit("all")
        if not state.wait_idle(900):
            raise RuntimeError("the pipeline did not finish in 15 minutes")
        sel = state.output("selection")
        if sel is None:
            raise RuntimeError(f"selection did not run: {state.trial.records.get('selection')}")
        result["lifted"] = len(sel.costs)
        result["setup_s"] = time.perf_counter() - t_setup
        cloud = app.shared.cloud
        result["cloud_points"] = int(cloud.points.shape[0]) if cloud is not None else 0
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=_chromium(), headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(app.url)
                page.get_by_role("button", name="Next step").first.wait_for(timeout=30_000)
                deadline = time.monotonic() + 10
                while not [v for k, v in app.views.items() if k >= 0] and time.monotonic() < deadline:
                    time.sleep(0.05)
                view = next(v for k, v in app.views.items() if k >= 0)
                page.get_by_role("tab", name="Constraints").click()
                time.sleep(1.0)
                result.update(_bench_apply(state, view, page, repeats))
                page.get_by_role("tab", name="Rollouts").click()
                time.sleep(0.5)
                result.update(_bench_slider(state, view, page, steps))
            finally:
                browser.close()
    finally:
        app._stop.set()
        state.close()
        server.stop()
        if tmp is not None:
            tmp.cleanup()
    result["load_average"] = os.getloadavg()[0]
    result["cpus"] = os.cpu_count()
    result["apply_target_ms"] = TARGET_APPLY_MS
    result["fps_target"] = TARGET_FPS
    result["apply_ratio_to_target"] = result["apply_ms_median"] / TARGET_APPLY_MS
    result["fps_ratio_to_target"] = result["slider_fps"] / TARGET_FPS
    if out:
        out.write(format_result(result) + "\n")
    return result


def _bench_apply(state, view, page, repeats: int) -> dict[str, Any]:
    browser_ms, server_ms, idle_ms = [], [], []
    for i in range(repeats):
        state.wait_idle(900)  # the re-optimization of the previous edit is not counted
        source = _tweak(state.trial.program.source, i)
        view.constraints.editor.value = source
        time.sleep(0.3)  # the editor's new text has reached the page
        # The clock starts on an idle page: what the previous edit's re-optimization still has the page
        # drawing is not part of this edit (the issue excludes the re-optimization).
        idle_ms.append(float(page.evaluate(_IDLE_JS, [10, 20_000])))
        marker = f"Costs under v{state.trial.program.version + 1}"
        n = len(state.edit_results)
        ms = page.evaluate(_APPLY_JS, [marker, 20_000])
        if ms < 0:
            raise RuntimeError(f"apply {i}: the page never showed {marker!r} ({ms})")
        browser_ms.append(float(ms))
        deadline = time.monotonic() + 900
        while len(state.edit_results) <= n and time.monotonic() < deadline:
            time.sleep(0.01)
        res = state.edit_results[-1]
        server_ms.append(1000.0 * (res.costs_pushed_s or float("nan")))
    return {"apply_ms": browser_ms, "apply_ms_median": statistics.median(browser_ms),
            "apply_server_ms": server_ms, "apply_server_ms_median": statistics.median(server_ms),
            "page_settle_ms": idle_ms}


def _bench_slider(state, view, page, steps: int) -> dict[str, Any]:
    # Server side first: the redraw a slider move triggers (gallery, overlay, evidence, scene nodes).
    server_ms = []
    for t in range(1, state.n_frames()):
        t0 = time.perf_counter()
        view.time.set_frame(t)
        server_ms.append(1000.0 * (time.perf_counter() - t0))
    view.time.set_frame(0)
    time.sleep(0.5)
    name = f"{view.scene.prefix}/gripper_frame"
    if view.scene.gripper_frame is None:  # no trajectory (nothing accepted): the rollout's points follow
        name = f"{view.scene.prefix}/now"
    page.mouse.click(760, 600)  # focus the page (not an input) so that the arrow key is a shortcut
    time.sleep(0.3)
    ceiling = float(page.evaluate(_RENDER_CEILING_JS))
    got = page.evaluate(_STEP_JS, [name, min(steps, state.n_frames() - 1), 5_000])
    if "error" in got:
        raise RuntimeError(f"time slider: {got['error']}")
    times = got["times"]
    return {"slider_node": name, "slider_steps": len(times), "slider_ms_median": statistics.median(times),
            "slider_ms_max": max(times), "slider_fps": 1000.0 * len(times) / got["total"],
            "slider_server_ms_median": statistics.median(server_ms),
            "slider_server_fps": 1000.0 / statistics.median(server_ms),
            "render_ceiling_fps": ceiling, "slider_ratio_to_ceiling": 1000.0 * len(times) / got["total"] / ceiling}


def format_result(r: dict[str, Any]) -> str:
    """The lines `bench viewer` prints."""
    ok_a = "ok" if r["apply_ms_median"] <= TARGET_APPLY_MS else "MISSED"
    ok_b = "ok" if r["slider_fps"] >= TARGET_FPS else "MISSED"
    return "\n".join([
        f"bench viewer: task {r['task']}, N = {r['n_rollouts']} ({r['lifted']} lifted), T = {r['n_frames']}, "
        f"cloud {r['cloud_points']} points (headless Chromium, software WebGL)",
        f"(a) Apply -> costs in the browser: median {r['apply_ms_median']:.0f} ms over {len(r['apply_ms'])} edits "
        f"({', '.join(f'{x:.0f}' for x in r['apply_ms'])}), each clicked on an idle page (it took "
        f"{max(r['page_settle_ms']) / 1000:.1f} s at most to draw the previous edit's re-optimization); "
        f"server side {r['apply_server_ms_median']:.0f} ms; "
        f"target <= {TARGET_APPLY_MS:.0f} ms: {ok_a} (ratio {r['apply_ratio_to_target']:.2f})",
        f"(b) time slider -> scene: {r['slider_fps']:.1f} fps over {r['slider_steps']} steps (median step "
        f"{r['slider_ms_median']:.0f} ms, worst {r['slider_ms_max']:.0f} ms); server side "
        f"{r['slider_server_ms_median']:.1f} ms a step ({r['slider_server_fps']:.0f} fps); "
        f"target >= {TARGET_FPS:.0f} fps: {ok_b} (ratio {r['fps_ratio_to_target']:.2f})",
        f"    the page itself draws at most {r['render_ceiling_fps']:.1f} fps with the cloud loaded "
        f"(forced re-renders, same run): the slider reaches {r['slider_ratio_to_ceiling']:.2f} of that ceiling",
        f"load average {r.get('load_average', float('nan')):.1f} on {r.get('cpus', '?')} CPUs during the run",
    ])


def main(argv: list[str] | None = None) -> int:
    """`python -m emboalign_viz.bench.viewer [--json] [--n N] [--frames T]` (the CLI wires the same)."""
    p = argparse.ArgumentParser(prog="emboalign-viz bench viewer")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--frames", type=int, default=48)
    args = p.parse_args(argv)
    if args.json:  # one JSON object on stdout: viser's banner and the rest go to stderr
        with contextlib.redirect_stdout(sys.stderr):
            r = bench_viewer(args.n, args.frames, out=False)
        print(json.dumps(r))
    else:
        bench_viewer(args.n, args.frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
