"""How many skips the verification page's second opinion turns into accepts (issue 29), in the loop.

For each seed, the demo's synthetic world (`every9d demo`'s settings) runs through the demo's loop
(`run_simulated_loop`, budgets 12 + 6) twice, in two workspaces sharing the reconstruction artifacts:
- the paper's verifier, who sees the shown pose only (the demo's protocol);
- a verifier who, about to skip a video for its pose, looks at its second opinion too (the page's O key:
  the pose with its TOP reversed, placed by the align stage) and takes it where it is within 30 degrees.
Printed per seed and iteration: accepts, skips, accepts through the second opinion; and the final
symmetry-aware Acc@30 of the good videos (every frame, `demo.accuracy_over`), both runs side by side.

    .venv/bin/python benchmarks/bench_second_opinion.py --out /tmp/e9d/so_loop --seeds 0 1 \\
        [--set alignment.pooled_choice=up-gated ...]

The second opinion is `alignment.second_placement`'s: the TOP reversal, or with `alignment.pooled_choice`
the other channel set's placement where it differs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--set", dest="settings", action="append", default=[], help="SECTION.FIELD=VALUE, both runs")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(2)
    from every9d.cache import config_key
    from every9d.data.loaders import load_sequence
    from every9d.demo import DemoConfig, _workspace, _world, accuracy_over
    from every9d.pipeline.executors import make_executor
    from every9d.pipeline.iterate import run_simulated_loop
    from every9d.pipeline.stages import run_reconstruct

    print(
        "| seed | verifier | iteration | accept | of which via the second opinion | skip | filter | Acc@30 sym (final) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        cfg = DemoConfig(seed=seed)
        if args.settings:  # the demo's pipeline config with the settings on top
            from dataclasses import replace

            from every9d.pipeline.config import parse_overrides

            cfg = replace(cfg, pipeline=parse_overrides(args.settings, cfg.pipeline))
        root = args.out / f"seed{seed}"
        ids = _world(root / "world", cfg, lambda s: None)
        executor = make_executor("local", cfg.workers)
        bad = {v for v in ids if load_sequence(root / "world", "synth", v).meta.get("bad")}
        for use in (False, True):
            t = time.perf_counter()
            tag = f"-{config_key(args.settings)}" if args.settings else ""
            ws, _ = _workspace(
                root / (("ws-second" if use else "ws-paper") + tag), root / "world", cfg, root / "artifacts"
            )
            run_reconstruct(ws, executor)
            logs: list[str] = []
            run_simulated_loop(ws, list(cfg.budgets), executor, seed=cfg.seed, log=logs.append, second_opinion=use)
            good = [v for v in ids if v not in bad and v in set(ws.done_videos("reconstruct"))]
            acc = accuracy_over(ws, good)[0]["acc30_sym"]
            who = "looks at the second opinion" if use else "paper (shown pose only)"
            for it in ws.iterations():
                ds = ws.decisions(it)
                n = {k: sum(d.decision == k for d in ds.values()) for k in ("accept", "skip", "filter")}
                via = sum(d.decision == "accept" and d.reason == "second opinion" for d in ds.values())
                last = it == max(ws.iterations())
                print(
                    f"| {seed} | {who} | {it} | {n['accept']} | {via} | {n['skip']} | {n['filter']} | "
                    f"{f'{100 * acc:.1f}' if last else ''} |",
                    flush=True,
                )
            ws.close()
            print(f"<!-- seed {seed}, {who}: {time.perf_counter() - t:.0f} s -->", flush=True)
    executor.close() if hasattr(executor, "close") else None


if __name__ == "__main__":
    main()
