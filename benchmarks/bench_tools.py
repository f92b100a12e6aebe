"""The browser tools, timed in headless Chromium on a synthetic world (Debian's chromium + Playwright).

1. Verification, next-item latency: key press -> next item painted (the page's own measure: the key
   event's time stamp to two animation frames after the new views are in the page), p50/p95, with the
   tool's prefetch; baseline in the same run: what the next item costs without prefetch (decision,
   lease and render requests, then decoding, as a tool without prefetch would do after each key).
2. Verification, the tool's own seconds per decision, one at a time vs grid (12 a page: the wrong ones
   clicked, Enter accepts the rest), deciding as the simulated verifier does (ground truth) as fast as
   the tool lets a script go; plus the key presses / clicks per decision. A person adds looking time:
   the paper's figure is about 2 s per verification.
3. Annotation: a scripted annotator (an oracle that sees the ground truth) opens each fresh reference,
   picks the best of the 24 axis-aligned frames (C / Shift+C, G) and then the best 1/15 degree key
   until the frame is within 5 degrees (symmetry-aware) of the ground truth; key presses and seconds
   per reference, mean over categories; against the paper's about 4 minutes per annotation (which
   includes a person's looking and checking, which the script does not have: its key count is a lower
   bound for a person, its seconds the tool's own response time).

    PYTHONPATH=src nice -n 10 .venv/bin/python benchmarks/bench_tools.py
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ARGS = [
    "--no-sandbox",
    "--use-gl=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
CONFIG = {
    "reconstruction": {"sample_frames": 10, "max_points": 20000},
    "surface": {"target_vertices": 200},
    "features": {"backend": "rgb", "embedding_frames": 4, "max_views": 4, "zbuffer_size": 48, "image_size": 32},
    "alignment": {"n_hypotheses": 32, "refine_steps": 2, "max_views": 2, "pca_dim": 8, "rescore_top": 4, "top_k": 1},
}
PACE_S = 0.5  # "paced": seconds a scripted verifier waits before each key (a person needs about 2 s)
CATEGORIES = ("mug", "chair", "shoe", "bottle", "bowl", "spatula", "suitcase", "banana")


def build(root: Path, categories, per_category: int) -> tuple[Path, Path]:
    """(clustered workspace, aligned workspace) of a synthetic world."""
    from every9d.data.synthetic import SynthConfig, generate_world
    from every9d.pipeline.executors import ProcessExecutor
    from every9d.pipeline.simulation import simulate_annotations
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct
    from every9d.pipeline.workspace import Workspace

    generate_world(
        root / "world",
        SynthConfig(
            categories=tuple(categories),
            videos_per_category=per_category,
            frames=16,
            size=128,
            n_bad=0,
            clutter=False,
            shadows=False,
            overwrite=True,
            progress=True,
        ),
    )
    ws, _, _ = init_workspace(root / "clustered", root / "world", "synth", CONFIG)
    ex = ProcessExecutor(2)
    try:
        run_reconstruct(ws, ex, progress=True)
        run_cluster(ws, grouping="category")
        ws.close()
        shutil.copytree(root / "clustered", root / "aligned")
        ws = Workspace.open(root / "aligned")
        simulate_annotations(ws)
        run_align(ws, ex, progress=True)
        ws.close()
    finally:
        ex.close()
    return root / "clustered", root / "aligned"


def pct(xs, q):
    return float(np.percentile(np.asarray(xs, float), q))


# ---- verification ------------------------------------------------------------------------------

NO_PREFETCH_JS = """async (n) => {
  const session = "bench-noprefetch-" + Math.random().toString(16).slice(2, 10);
  const post = async (a, b) => (await fetch("/api/" + a, {method: "POST", headers: {"Content-Type": "application/json"},
                                  body: JSON.stringify(Object.assign({session}, b))})).json();
  const out = [];
  let cur = (await post("items", {want: 1})).items[0];
  for (let i = 0; i < n && cur; i++) {
    const t0 = performance.now();
    await post("decide", {decisions: [{video_id: cur.video_id, decision: "accept"}]});
    const j = await post("items", {want: 1});
    cur = j.items[0];
    if (!cur) break;
    const img = new Image(); img.src = cur.views; await img.decode();
    await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
    out.push(performance.now() - t0);
  }
  return out;
}"""


def verify_bench(browser, ws_dir: Path, tmp: Path) -> dict:
    from every9d.pipeline.simulation import simulated_decision
    from every9d.pipeline.stages import verification_queue
    from every9d.pipeline.workspace import Workspace
    from every9d.tools.verify_app import FILTER_REASONS, VerifyConfig, VerifyServer

    res = {}
    for mode in ("single", "paced", "grid", "noprefetch"):
        d = tmp / f"verify-{mode}"
        shutil.copytree(ws_dir, d)
        ws = Workspace.open(d)
        it = ws.current_iteration()
        truth = {r.video_id: simulated_decision(ws, it, r.video_id) for r in verification_queue(ws)}
        srv = VerifyServer(d, VerifyConfig(port=0, user=f"bench-{mode}"))
        page = browser.new_page(viewport={"width": 1250, "height": 800})
        if mode == "noprefetch":  # a document of the tool's origin without the tool's page (which would lease items)
            page.goto(srv.url.split("?")[0] + "api/none")
        else:
            page.goto(srv.url)
            page.evaluate("() => window.every9d.ready")
        n = len(truth)
        actions = 0
        t0 = time.perf_counter()
        if mode == "noprefetch":
            lat = page.evaluate(NO_PREFETCH_JS, n)
            res[mode] = {"latency_ms": lat}
        elif mode in ("single", "paced"):
            while True:
                shown = page.evaluate("() => window.every9d.shown()")
                if not shown:
                    break
                if mode == "paced":
                    time.sleep(PACE_S)  # a person looks before pressing
                decision, reason = truth[shown[0]]
                if decision == "filter":
                    page.keyboard.press("f")
                    page.keyboard.press(str(1 + FILTER_REASONS.index("bad reconstruction")))
                    actions += 2
                else:
                    page.keyboard.press("a" if decision == "accept" else "s")
                    actions += 1
                page.evaluate("() => window.every9d.settled()")
        else:
            page.keyboard.press("g")
            page.evaluate("() => window.every9d.settled()")
            while True:
                shown = page.evaluate("() => window.every9d.shown()")
                if not shown:
                    break
                for k, vid in enumerate(shown):
                    decision, _ = truth[vid]
                    clicks = {"accept": 0, "skip": 1, "filter": 2}[decision]
                    for _ in range(clicks):
                        page.locator(f'.tile[data-video-id="{vid}"]').click()  # (the reference tile leads)
                    actions += clicks
                page.keyboard.press("Enter")
                actions += 1
                page.evaluate("() => window.every9d.settled()")
        wall = time.perf_counter() - t0
        if mode != "noprefetch":
            lat = page.evaluate("() => window.every9d.latencies")
            decided = {v: d.decision for v, d in ws.decisions(it).items() if d.who == f"bench-{mode}"}
            if mode == "paced":
                wall -= PACE_S * n
            assert len(decided) == n, (mode, len(decided), n)
            wrong = sum(decided[v] != truth[v][0] for v in truth)
            res[mode] = {
                "n": n,
                "seconds_per_decision": wall / n,
                "actions_per_decision": actions / n,
                "latency_ms": lat,
                "wrong": wrong,
                "stats": page.evaluate("() => window.every9d.stats()"),
            }
        page.close()
        srv.stop()
        ws.close()
    return res


# ---- annotation --------------------------------------------------------------------------------

FINE = [  # the annotation tool's fine keys (Y/H LEFT, I/K BACK, J/L TOP; Shift: 15 degrees)
    ("y", 0, 1.0),
    ("h", 0, -1.0),
    ("i", 1, 1.0),
    ("k", 1, -1.0),
    ("j", 2, 1.0),
    ("l", 2, -1.0),
    ("Shift+Y", 0, 15.0),
    ("Shift+H", 0, -15.0),
    ("Shift+I", 1, 15.0),
    ("Shift+K", 1, -15.0),
    ("Shift+J", 2, 15.0),
    ("Shift+L", 2, -15.0),
]


def annotate_bench(browser, ws_dir: Path, tmp: Path, target_deg: float = 5.0) -> list[dict]:
    from every9d.pipeline.poses import recon_cameras
    from every9d.pipeline.simulation import load_ground_truth_sequence, simulated_annotation, symmetry_group
    from every9d.pipeline.workspace import Workspace
    from every9d.tools import annotation_math as F
    from every9d.tools.annotate_app import AnnotateApp, AnnotateConfig

    d = tmp / "annotate"
    shutil.copytree(ws_dir, d)
    ws = Workspace.open(d)
    app = AnnotateApp(d, AnnotateConfig(port=0, user="bench"))
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(app.url)
    out = []

    def wait(cond, timeout=60.0):
        t = time.time()
        while not cond():
            if time.time() - t > timeout:
                msgs = [u.message for u in app.clients.values()]
                raise RuntimeError(f"the annotation tool did not answer ({msgs})")
            time.sleep(0.005)

    try:
        wait(lambda: any(u.state is not None for u in app.clients.values()))
        page.get_by_text("Save annotation (Enter)").wait_for()
        time.sleep(1.0)  # the page registers its keys after drawing the panel
        ui = next(iter(app.clients.values()))
        done: set[str] = set()
        while ui.state is not None and ui.state.ref.video_id not in done:
            s = ui.state
            vid, cat = s.ref.video_id, s.ref.category
            seq = load_ground_truth_sequence(ws, vid)
            frames_n, cams = recon_cameras(ws, vid)
            R_gt = simulated_annotation(seq, frames_n, cams)[0].R
            group = symmetry_group(cat)

            def err(R):
                return float(np.degrees(group.error(R_gt, R)))

            presses = 0

            def press(key):
                nonlocal presses
                before = ui.state.actions
                page.keyboard.press(key)
                presses += 1
                wait(lambda: ui.state.actions > before)

            t0 = time.perf_counter()
            start_err = err(s.R)
            k0 = s.frame_index
            options = [(round(err(s.R), 3), 0, [])]
            for k in range(1, 24):
                keys = ["c"] * k if k <= 12 else ["Shift+C"] * (24 - k)
                cand = s.frames[(k0 + k) % 24]
                options.append((round(err(cand), 3), len(keys), keys))
                options.append((round(err(F.align_axis(cand, 2, s.up)), 3), len(keys) + 1, keys + ["g"]))
            # a person stops at the first good-enough frame: the fewest keys within the target, else the closest
            good = [o for o in options if o[0] <= target_deg]
            best = min(good, key=lambda o: (o[1], o[0])) if good else min(options, key=lambda o: (o[0], o[1]))
            for key in best[2]:
                press(key)
            while err(ui.state.R) > target_deg and presses < 200:
                R = ui.state.R
                cur = err(R)
                key, e = min(((key, err(F.turn(R, axis, deg))) for key, axis, deg in FINE), key=lambda x: x[1])
                if e >= cur - 1e-9:
                    break
                press(key)
            seconds = time.perf_counter() - t0
            final = err(ui.state.R)
            page.keyboard.press("Enter")
            wait(lambda: ws.annotation(vid) is not None)
            saved = err(ws.annotation(vid).world_from_obj.R)
            out.append(
                {
                    "video": vid,
                    "category": cat,
                    "group": group.name,
                    "start_deg": start_err,
                    "presses": presses,
                    "seconds": seconds,
                    "final_deg": final,
                    "saved_deg": saved,
                }
            )
            done.add(vid)
            wait(lambda: ui.state is None or ui.state.ref.video_id != vid)
        page.screenshot(path=str(tmp / "annotate_done.png"))
    finally:
        page.close()
        app.stop()
        ws.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--categories", type=int, default=len(CATEGORIES), help="how many of the bench's categories")
    ap.add_argument("--per-category", type=int, default=8, help="videos per category")
    ap.add_argument(
        "--workdir", type=Path, default=None, help="keep the world and workspaces here (default: a temp dir)"
    )
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    tmp = args.workdir or Path(tempfile.mkdtemp(prefix="every9d-bench-tools-"))
    tmp.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    if (tmp / "data" / "aligned").exists():  # a kept --workdir: reuse its world
        clustered, aligned = tmp / "data" / "clustered", tmp / "data" / "aligned"
        for old in ("verify-single", "verify-paced", "verify-grid", "verify-noprefetch", "annotate"):
            shutil.rmtree(tmp / old, ignore_errors=True)
    else:
        clustered, aligned = build(tmp / "data", CATEGORIES[: args.categories], args.per_category)
    print(f"built the synthetic world and workspaces in {time.perf_counter() - t:.0f} s ({tmp})", file=sys.stderr)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
        try:
            v = verify_bench(browser, aligned, tmp)
            a = annotate_bench(browser, clustered, tmp)
        finally:
            browser.close()
    print("\n## verification: next item after a key press (ms, in the browser)")
    print(f"{'':28s} {'n':>4s} {'p50':>7s} {'p95':>7s} {'max':>7s}")
    for name, key in (
        ("one at a time (prefetch)", "single"),
        (f"one at a time, {PACE_S:g} s pace", "paced"),
        ("grid page (prefetch)", "grid"),
        ("no prefetch (baseline)", "noprefetch"),
    ):
        lat = v[key]["latency_ms"]
        if not lat:
            print(f"{name:28s}    0 (no measurement)")
            continue
        print(f"{name:28s} {len(lat):4d} {pct(lat, 50):7.1f} {pct(lat, 95):7.1f} {max(lat):7.1f}")
    base, pre = pct(v["noprefetch"]["latency_ms"], 50), pct(v["single"]["latency_ms"], 50)
    print(f"prefetch: p50 {base / pre:.1f}x faster than without")
    print("\n## verification: the tool's own seconds per decision (scripted verifier, simulated decisions)")
    for name, key in (("one at a time", "single"), ("grid of 12", "grid")):
        r = v[key]
        if not r["n"]:
            continue
        print(
            f"{name:14s} {r['n']} decisions: {r['seconds_per_decision']:.3f} s per decision, "
            f"{r['actions_per_decision']:.2f} key presses/clicks per decision, {r['wrong']} differ from the intended"
        )
    speed = v["single"]["seconds_per_decision"] / v["grid"]["seconds_per_decision"]
    fewer = v["single"]["actions_per_decision"] / v["grid"]["actions_per_decision"]
    print(
        f"grid vs one at a time: {speed:.2f}x the decisions per second, {fewer:.1f}x fewer actions per decision "
        "(paper: about 2 s per verification by a person)"
    )
    print("\n## annotation: scripted annotator, fresh reference -> within 5 deg (symmetry-aware) of ground truth")
    print(f"{'category':16s} {'group':14s} {'start':>6s} {'keys':>5s} {'seconds':>8s} {'final':>6s} {'saved':>6s}")
    for r in a:
        print(
            f"{r['category']:16s} {r['group']:14s} {r['start_deg']:6.1f} {r['presses']:5d} {r['seconds']:8.2f} "
            f"{r['final_deg']:6.2f} {r['saved_deg']:6.2f}"
        )
    keys = statistics.mean(r["presses"] for r in a)
    secs = statistics.mean(r["seconds"] for r in a)
    all_within = all(r["saved_deg"] <= 5 for r in a)
    print(
        f"mean over {len(a)} categories: {keys:.1f} key presses, {secs:.2f} s of tool time per reference "
        f"(paper: about 240 s per annotation by a person); all saved within 5 deg: {all_within}"
    )
    if args.workdir is None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
