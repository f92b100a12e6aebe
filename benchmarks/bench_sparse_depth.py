"""The export's sparse depth (issue 31, deliverable 5) end to end, on a real-mesh set read without its depth maps.

heldout-dev in the CO3Dv2 layout is loaded with `data.depths=off`, so every video is one without depth of its
own, as phone clips are. The demo's simulated loop runs one iteration (budget 6, the ground truth of
`gt/sequences.json`), then `export_workspace`. Printed: the samples' depth kinds and, per sample with depth,
the share of its mask's pixels that have a depth.

    .venv/bin/python benchmarks/bench_sparse_depth.py [--data ../shared/heldout-dev] [--out /tmp/e9d/nodepth]
"""

import argparse
from pathlib import Path

import numpy as np

from every9d.export.from_workspace import export_workspace
from every9d.export.inputs import ExportOptions
from every9d.export.loader import ShardDataset
from every9d.pipeline.executors import make_executor
from every9d.pipeline.iterate import run_simulated_loop
from every9d.pipeline.simulation import load_truth_file
from every9d.pipeline.stages import init_workspace, run_reconstruct


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "heldout-dev")
    ap.add_argument("--out", type=Path, default=Path("/tmp/e9d/nodepth"))
    args = ap.parse_args()
    root, dev = args.out, args.data
    ws, added, failures = init_workspace(root / "ws", dev / "co3d", "co3d", {"data": {"depths": "off"}})
    print("added", added, "failures", len(failures))
    ex = make_executor("local", 2)
    rep = run_reconstruct(ws, ex)
    print("reconstruct", rep.done, rep.failed)
    run_simulated_loop(ws, [6], ex, seed=0, truth=load_truth_file(dev / "gt" / "sequences.json"))
    out = root / "export"
    r = export_workspace(
        ws, out, ExportOptions(min_videos=2, test_videos=1, test_frames=3, shard_size=64, progress=False)
    )
    print("exported", r.n_videos, "failures", r.failures[:2])
    kinds, fill = {}, []
    for s in ShardDataset(out, "train", shuffle=False):
        kinds[s["depth_kind"]] = kinds.get(s["depth_kind"], 0) + 1
        if s["has_depth"]:
            d = np.asarray(s["depth"]).squeeze()
            m = np.asarray(s["mask"]).squeeze() > 0.5
            fill.append(((d > 0) & m).sum() / max(m.sum(), 1))
    print(
        "depth kinds", kinds, "share of mask pixels with depth: median %.3f, min %.3f" % (np.median(fill), np.min(fill))
    )


if __name__ == "__main__":
    main()
