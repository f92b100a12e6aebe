"""The pose model on CPU against the trivial baseline, in one run: symmetry-aware Acc@30 and 3D IoU.

    nice -n 10 .venv/bin/python benchmarks/bench_model.py [--data EXPORT_DIR] [--steps 600] [--work DIR]

Without --data it renders a small synthetic world (cached in --work), makes the export's per-frame
crops from it (tests/synthetic_samples.py: the last video of each category is the test split) and
trains, for the same number of steps each:
  image+points, symmetry-aware loss | image+points, plain loss | image-only, symmetry-aware loss
(the tiny network of the tests: frozen EfficientNet-Lite0 with its shipped weights, a three-stage
LitePT-style backbone). The trivial baseline is the per-category mean cam_from_obj pose of the train
split (`every9d.model.baseline`). Everything is scored by `every9d.evaluation.evaluate` on the test split;
the per-group table shows the symmetric categories apart.
With --data it reads an export (shards/ and gt/{train,test}.jsonl) through `every9d.model.data`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

DEFAULT_CATEGORIES = (
    "mug",
    "chair",
    "shoe",
    "laptop computer",
    "car automobile",
    "knife",
    "bottle",
    "bowl",
    "spatula",
    "suitcase",
    "chopping board",
    "dumbbell",
)


class ShuffledBatches:
    """A data source over one collated batch of all training samples: a new permutation every epoch."""

    def __init__(self, full: dict, batch_size: int, seed: int = 0):
        self.full, self.batch_size, self.seed = full, batch_size, seed
        self.n = len(full["key"])

    def __call__(self, epoch: int, rank: int = 0, world_size: int = 1):
        import torch

        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        for i in range(0, self.n - self.batch_size + 1, self.batch_size):
            idx = perm[i : i + self.batch_size]
            t = torch.from_numpy(idx)
            yield {k: (v[t] if hasattr(v, "shape") else [v[j] for j in idx]) for k, v in self.full.items()}


def ambiguous_labels(samples: list[dict], seed: int) -> list[dict]:
    """Each video's labels turned by one random element of its category's symmetry group, the same for all
    its frames: what annotators of real videos give when a rule leaves an axis free (a bottle's front is
    wherever they put it). The synthetic world's own labels are consistent across instances instead."""
    from every9d.geometry.rotations import random_rotations
    from every9d.orientation.symmetry import group_from_name

    rng = np.random.default_rng([seed, 77])
    turn: dict[str, np.ndarray] = {}
    out = []
    for s in samples:
        if s["video_id"] not in turn:
            g = group_from_name(s["symmetry"])
            E = None if g.kind == "SO3" else (g.elements(360) if g.continuous else g.cube_elements())
            turn[s["video_id"]] = random_rotations(1, rng)[0] if E is None else E[rng.integers(len(E))]
        out.append({**s, "R": (np.asarray(s["R"]) @ turn[s["video_id"]]).tolist()})
    return out


def synthetic_data(args):
    """{"consistent": (source, gt_train), "ambiguous": (...)}, test batches, gt_test."""
    import synthetic_samples as ss

    from every9d.data.synthetic import SynthConfig, generate_world

    world = (
        args.work / f"world_{len(args.categories)}c_{args.videos}v_{args.frames}f_{args.render}px_s{args.world_seed}"
    )
    if not (world / "world.json").exists():
        t0 = time.perf_counter()
        generate_world(
            world,
            SynthConfig(
                categories=tuple(args.categories),
                videos_per_category=args.videos,
                frames=args.frames,
                size=args.render,
                n_bad=0,
                seed=args.world_seed,
                workers=1,
            ),
        )
        print(f"rendered {len(args.categories) * args.videos} videos in {time.perf_counter() - t0:.0f} s")
    samples = ss.world_samples(world, test_videos=args.test_videos, max_size=args.crop)
    train = [s for s in samples if s["split"] == "train"]
    test = [s for s in samples if s["split"] == "test"]
    regimes = {}
    for regime, labelled in (("consistent", train), ("ambiguous", ambiguous_labels(train, args.world_seed))):
        full = ss.collate(labelled, args.crop)
        full["image_id"] = [f"{s['video_id']}/{s['frame']}" for s in labelled]
        regimes[regime] = (ShuffledBatches(full, args.batch_size, args.seed), ss.gt_records(labelled))
    test_batches = ss.make_batches(test, 32, args.crop)
    print(
        f"world {world.name}: {len(train)} train crops, {len(test)} test crops "
        f"({len({s['video_id'] for s in test})} unseen test videos)"
    )
    return regimes, lambda: test_batches, ss.gt_records(test)


def export_data(args):
    from every9d.evaluation import load_records
    from every9d.model.data import ExportData, export_batches

    source = ExportData(str(args.data), "train", args.batch_size, args.crop, args.seed)
    test = lambda: export_batches(args.data, "test", 32, args.crop)  # noqa: E731
    regimes = {"as exported": (source, load_records(args.data / "gt" / "train.jsonl"))}
    return regimes, test, load_records(args.data / "gt" / "test.jsonl")


def summarize(name: str, report, seconds: float | None) -> dict:
    from every9d.orientation.symmetry import group_for

    o = report.overall
    kinds = {"identity": ("identity",), "discrete": ("C2", "D2"), "continuous": ("Cinf", "Cinf+flip", "SO3")}
    row = {
        "variant": name,
        "acc30": o["acc30"],
        "acc30_sym": o["acc30_sym"],
        "iou3d_sym": o["iou3d_sym"],
        "median_sym_deg": o["median_err_sym_deg"],
        "seconds": seconds,
    }
    for label, ks in kinds.items():
        ms = [m for c, m in report.per_category.items() if group_for(c).kind in ks]
        row[f"acc30_sym_{label}"] = float(np.mean([m["acc30_sym"] for m in ms])) if ms else float("nan")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="an export directory (shards/, gt/) instead of the synthetic world")
    ap.add_argument(
        "--work", type=Path, default=Path("/tmp/every9d_bench_model"), help="cache of the rendered world and runs"
    )
    ap.add_argument("--categories", nargs="+", default=list(DEFAULT_CATEGORIES))
    ap.add_argument("--videos", type=int, default=8, help="videos per category")
    ap.add_argument("--test-videos", type=int, default=2, help="the last videos of each category form the test split")
    ap.add_argument("--world-seed", type=int, default=0, help="seed of the rendered world")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--render", type=int, default=128, help="rendered image size")
    ap.add_argument("--crop", type=int, default=96, help="crop side (collate size and encoder input)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=3e-3, help="higher than the paper's 1e-4 for a minutes-long run")
    ap.add_argument("--grad-clip", type=float, default=1.0, help="gradient-norm clipping (0: off)")
    ap.add_argument("--decay-every", type=int, default=100, help="steps per 0.98 decay of the learning rate")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="seed of initialisation, batch order and point sampling")
    ap.add_argument(
        "--variants",
        nargs="*",
        default=["points-sym", "points-plain", "image-sym"],
        choices=["points-sym", "points-plain", "image-sym", "image-plain"],
    )
    ap.add_argument(
        "--ambiguous-variants",
        nargs="*",
        default=["points-sym", "points-plain"],
        choices=["points-sym", "points-plain", "image-sym", "image-plain"],
        help="variants also trained on labels turned per video by a random symmetry (synthetic only)",
    )
    ap.add_argument("--out", type=Path, help="write the table as JSON here")
    args = ap.parse_args()

    import torch

    from every9d.evaluation import evaluate
    from every9d.model.baseline import MeanPoseBaseline
    from every9d.model.config import LossConfig, TrainConfig, tiny_model_config
    from every9d.model.inference import predict
    from every9d.model.network import count_parameters, format_parameters
    from every9d.model.runs import load_model
    from every9d.model.training import train

    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    regimes, test_batches, gt_test = export_data(args) if args.data else synthetic_data(args)
    plan = [(r, args.variants if r != "ambiguous" else args.ambiguous_variants) for r in regimes]

    rows = []
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for regime, variants in plan:
        if not variants and regime == "ambiguous":
            continue
        source, gt_train = regimes[regime]
        t0 = time.perf_counter()
        base = MeanPoseBaseline.fit(gt_train)
        rows.append(
            summarize(
                f"[{regime}] mean pose of the train split (trivial)",
                evaluate(gt_test, base.predict(gt_test)),
                time.perf_counter() - t0,
            )
        )
        for variant in variants:
            points, loss = variant.split("-")
            mcfg = tiny_model_config(image_size=args.crop)
            mcfg.points.enabled = points == "points"
            mcfg.encoder.cache_size = 1_000_000  # frozen encoder, crops not augmented: encode each crop once
            tcfg = TrainConfig(
                steps=args.steps,
                batch_size=args.batch_size,
                lr=args.lr,
                decay_every=args.decay_every,
                checkpoint_every=args.steps,
                seed=args.seed,
                device="cpu",
                crop_size=args.crop,
                grad_clip=args.grad_clip,
                loss=LossConfig(symmetry_aware=loss == "sym"),
                progress=True,
            )
            run = args.work / f"run-{stamp}-{regime.replace(' ', '_')}-{variant}"
            t0 = time.perf_counter()
            res = train(source, run, mcfg, tcfg)
            seconds = time.perf_counter() - t0
            report = evaluate(gt_test, predict(load_model(run), test_batches()))
            label = (
                f"[{regime}] "
                + {"points": "image+points", "image": "image only"}[points]
                + f", {'symmetry-aware' if loss == 'sym' else 'plain'} loss"
            )
            rows.append(summarize(label, report, seconds))
            print(
                f"{label}: {format_parameters(count_parameters(load_model(run)))}; "
                f"final train loss {res.last['loss']:.3f}"
            )
            (run / "report.json").write_text(json.dumps(report.to_dict(), indent=1))
            print(report.table())

    print(
        f"\n{args.steps} steps x batch {args.batch_size}, crops {args.crop} px, lr {args.lr:g} (x0.98 every "
        f"{args.decay_every}), gradient clip {args.grad_clip:g}, {args.threads} thread(s); test = unseen videos; "
        "accuracies and IoU in %"
    )
    head = (
        f"{'variant':60s} {'Acc30':>6s} {'Acc30s':>6s} {'IoUs':>6s} {'med s':>6s} {'id':>6s} {'C2/D2':>6s} "
        f"{'cont.':>6s} {'train s':>8s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['variant']:60s} {100 * r['acc30']:6.1f} {100 * r['acc30_sym']:6.1f} {100 * r['iou3d_sym']:6.1f} "
            f"{r['median_sym_deg']:6.1f} {100 * r['acc30_sym_identity']:6.1f} {100 * r['acc30_sym_discrete']:6.1f} "
            f"{100 * r['acc30_sym_continuous']:6.1f} {r['seconds']:8.0f}"
        )
    print(
        "Acc30 = plain Acc@30, Acc30s / IoUs / med s = symmetry-aware Acc@30, 3D IoU and median error (deg), means "
        "over categories; id, C2/D2, cont. = Acc30s over the categories of the identity, discrete and continuous groups"
    )
    base = {}
    for r in rows:
        regime = r["variant"].split("]")[0] + "]"
        if "trivial" in r["variant"]:
            base[regime] = r
            continue
        b = base[regime]
        print(
            f"{r['variant']}: Acc@30 sym {100 * (r['acc30_sym'] - b['acc30_sym']):+.1f} points, "
            f"3D IoU sym {100 * (r['iou3d_sym'] - b['iou3d_sym']):+.1f} points vs the trivial baseline"
        )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
