"""every9d.export on a tiny synthetic world whose ground truth is the accepted pose (export_fixtures.py):
export -> Parquet -> shards -> loader keeps every pose, the split, the sidecar, errors, atomicity."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import export_fixtures as fx
import numpy as np
import pytest

from every9d.data.loaders import load_sequence
from every9d.errors import InputError
from every9d.export import crops
from every9d.export.dataset import export_dataset
from every9d.export.inputs import DatasetInfo, ExportInput, ExportOptions, ExportVideo
from every9d.export.shards import escape_video_id, parse_key, sample_key, unescape_video_id
from every9d.export.sidecar import apply_sidecar, load_sidecar
from every9d.export.split import draw_split, read_split, video_rank
from every9d.export.table import iter_frame_batches
from every9d.geometry import Similarity


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    ids = fx.make_world(root)
    return root, ids


@pytest.fixture(scope="module")
def exported(world, tmp_path_factory):
    root, _ = world
    out = tmp_path_factory.mktemp("exports") / "DIR"
    report = export_dataset(fx.gt_input(root), out, fx.OPTIONS)
    return out, report


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _frames(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(out / "frames.parquet").to_pylist()


# --- the round trip ----------------------------------------------------------------------------------


def test_export_writes_every_file_and_counts(exported):
    out, report = exported
    for rel in (
        "poses.jsonl",
        "videos.jsonl",
        "frames.parquet",
        "gt/train.jsonl",
        "gt/test.jsonl",
        "split.json",
        "shards/index.json",
        "sidecar/synth.json",
        "stats.json",
        "export.json",
    ):
        assert (out / rel).is_file(), rel
    n_videos = len(fx.CATS) * fx.VIDEOS_PER_CATEGORY
    assert report.failures == []
    assert report.n_videos == n_videos and report.n_frames == n_videos * fx.FRAMES
    assert report.n_test_videos == len(fx.CATS) * fx.OPTIONS.test_videos
    assert report.n_test_samples == report.n_test_videos * fx.OPTIONS.test_frames
    assert report.n_train_samples == report.n_train_videos * fx.FRAMES  # every frame has a mask here
    index = json.loads((out / "shards/index.json").read_text())["shards"]
    assert sum(s["n"] for s in index["train"]) == report.n_train_samples
    assert [s["n"] for s in index["train"]][:-1] == [fx.OPTIONS.shard_size] * (len(index["train"]) - 1)
    files = [s["file"] for s in index["train"] + index["test"]]
    assert sorted(os.listdir(out / "shards")) == sorted(files + ["index.json"])
    assert not [p for p in out.parent.iterdir() if ".partial-" in p.name]


def test_parquet_and_gt_files_keep_the_dataset_poses(world, exported):
    """Poses were given in a reconstruction world (scale 1/2.5, random frame); frames.parquet, gt/*.jsonl
    must hold the dataset's own poses in metres, equal to the generator's gt.jsonl to 1e-6."""
    root, _ = world
    out, _ = exported
    gt = fx.world_gt(root)
    rows = _frames(out)
    assert len(rows) == len(fx.CATS) * fx.VIDEOS_PER_CATEGORY * fx.FRAMES
    for r in rows:
        g = gt[f"{r['video_id']}/{r['frame_number']}"]
        np.testing.assert_allclose(r["R"], g["R"], atol=1e-6)
        np.testing.assert_allclose(r["t"], g["t"], atol=1e-6)
        np.testing.assert_allclose(r["extent"], g["extent"], atol=1e-6)
        assert r["units"] == "dataset" and r["category"] == g["category"]
        assert (root / r["image_path"]).is_file() and r["image_frame_index"] is None
        assert r["symmetry"] and r["rule"].startswith("LEFT ") and r["super_category"]
        assert r["has_depth"] == (r["shard"] is not None)
    for split in ("train", "test"):
        recs = _jsonl(out / "gt" / f"{split}.jsonl")
        assert recs
        for rec in recs:
            g = gt[rec["image_id"]]
            np.testing.assert_allclose(rec["t"], g["t"], atol=1e-6)
            np.testing.assert_allclose(rec["R"], g["R"], atol=1e-6)
    test_rows = {f"{r['video_id']}/{r['frame_number']}" for r in rows if r["eval_frame"]}
    assert {rec["image_id"] for rec in _jsonl(out / "gt/test.jsonl")} == test_rows
    # poses.jsonl keeps the pipeline's format: reconstruction units (t / 2.5 of the metric one)
    for rec in _jsonl(out / "poses.jsonl"):
        np.testing.assert_allclose(np.asarray(rec["t"]) / fx.RECON_SCALE, gt[rec["image_id"]]["t"], atol=1e-6)
    videos = _jsonl(out / "videos.jsonl")
    assert {
        "video_id",
        "category",
        "iteration",
        "reference",
        "world_from_obj",
        "extent",
        "n_frames",
        "confidence",
        "accepted_by",
        "reason",
    } <= set(videos[0])


def test_parquet_is_streamed_as_nested_fixed_size_lists(exported):
    import pyarrow as pa
    import pyarrow.parquet as pq

    out, _ = exported
    schema = pq.read_schema(out / "frames.parquet")
    assert schema.field("R").type == pa.list_(pa.list_(pa.float64(), 3), 3)
    assert schema.field("t").type == pa.list_(pa.float64(), 3)
    assert schema.field("mask_bbox").type == pa.list_(pa.int32(), 4)
    assert b"description" in schema.field("crop_K").metadata
    assert json.loads(schema.metadata[b"every9d"])["schema_version"] == 1
    batches = list(iter_frame_batches(out / "frames.parquet", ["R", "t", "video_id"], batch_rows=10))
    assert len(batches) > 1 and batches[0]["R"].shape == (10, 3, 3)
    try:
        import pandas  # noqa: F401
    except ImportError:
        return
    df = pq.read_table(out / "frames.parquet").to_pandas()
    assert np.asarray(df["R"].iloc[0].tolist()).shape == (3, 3)


def test_shards_through_the_loader_keep_every_pose_and_the_crop_geometry(world, exported):
    """Every sample decodes to the dataset pose (1e-6); the crop's K, mask and depth agree with it: the
    depth pixels of the mask, unprojected with the crop's K, lie in the object's box."""
    from every9d.export.loader import ShardDataset, collate

    root, _ = world
    out, report = exported
    gt = fx.world_gt(root)
    rows = {r["sample_key"]: r for r in _frames(out) if r["sample_key"]}
    seen, seqs, n_resized = set(), {}, 0
    for split in ("train", "test"):
        ds = ShardDataset(out, split, shuffle=False)
        for s in ds:
            g = gt[f"{s['video_id']}/{s['frame']}"]
            for k in ("R", "t", "extent"):
                np.testing.assert_allclose(s[k], g[k], atol=1e-6)
            assert parse_key(s["key"]) == (s["video_id"], s["frame"]) and s["split"] == split
            row = rows[s["key"]]
            assert s["crop_box"] == row["crop_box"] and np.allclose(s["K"], row["crop_K"])
            side = s["rgb"].shape[0]
            assert s["rgb"].shape == (side, side, 3) and side <= fx.OPTIONS.max_side and s["has_depth"]
            inside = _box_fraction(s["depth"], s["mask"], np.asarray(s["K"]), s["R"], s["t"], s["extent"])
            assert inside > 0.97, (s["key"], inside)
            # the crop's K maps the original mask's centroid onto the stored mask's centroid
            seq = seqs.setdefault(s["video_id"], load_sequence(root, "synth", s["video_id"]))
            mask0 = seq.mask(int(np.flatnonzero(seq.frame_numbers == s["frame"])[0])) > 0.5
            K0 = np.asarray(row["K"])
            expect = np.asarray(s["K"]) @ np.linalg.inv(K0) @ np.append(_centroid(mask0), 1.0)
            resized = s["crop_box"][2] - s["crop_box"][0] != side  # nearest resampling moves edges by < 1/2 px
            np.testing.assert_allclose(_centroid(s["mask"]), expect[:2], atol=0.5 if resized else 1e-6)
            n_resized += resized
            b = collate([s], 24)
            # ... and so does the collated K for the resized image (the mask sent through the rgb path)
            as_rgb = dict(s, rgb=np.repeat(np.where(s["mask"], 255, 0).astype(np.uint8)[..., None], 3, axis=2))
            weights = collate([as_rgb], 24)["rgb"][0, 0].numpy()
            expect = b["K"][0].double().numpy() @ np.linalg.inv(s["K"]) @ np.append(_centroid(s["mask"]), 1.0)
            np.testing.assert_allclose(_centroid(weights), expect[:2], atol=0.1)
            for k in ("R", "t", "extent"):
                np.testing.assert_allclose(b[k][0].numpy(), np.asarray(g[k]), atol=1e-6)
            inside = _box_fraction(
                b["depth"][0, 0].numpy(),
                b["mask"][0, 0].numpy() > 0.5,
                b["K"][0].double().numpy(),
                s["R"],
                s["t"],
                s["extent"],
            )
            assert inside > 0.95, (s["key"], inside)
            seen.add(s["key"])
    assert len(seen) == report.n_train_samples + report.n_test_samples == len(rows)
    assert 0 < n_resized < len(seen)  # both kinds of crops were checked


def _centroid(mask) -> np.ndarray:
    """Mean pixel-centre position (u, v) of a mask (boolean or weights), pixel-corner convention."""
    w = np.asarray(mask, dtype=np.float64)
    v, u = np.mgrid[: w.shape[0], : w.shape[1]]
    return np.array([(w * (u + 0.5)).sum(), (w * (v + 0.5)).sum()]) / w.sum()


def _box_fraction(depth, mask, K, R, t, extent) -> float:
    """Fraction of the masked pixels with depth whose 3D point falls in the box, give or take the size of
    one pixel at that depth (silhouette pixels mix object and background)."""
    v, u = np.nonzero(mask & (depth > 0))
    assert len(u) > 10
    z = depth[v, u]
    rays = np.linalg.inv(K) @ np.stack([u + 0.5, v + 0.5, np.ones_like(u, float)])
    X_obj = np.asarray(R).T @ (rays * z - np.asarray(t)[:, None])
    slack = z / K[0, 0]
    return float(np.mean(np.all(np.abs(X_obj) <= np.asarray(extent)[:, None] / 2 + slack, axis=0)))


def test_eval_of_gt_test_against_itself_is_perfect(exported, tmp_path, capsys):
    from every9d.cli.app import main

    out, _ = exported
    gt = out / "gt/test.jsonl"
    with pytest.raises(SystemExit) as e:
        main(["eval", "--gt", str(gt), "--pred", str(gt), "--out", str(tmp_path / "r.json")])
    assert e.value.code == 0
    o = json.loads((tmp_path / "r.json").read_text())["overall"]
    assert o["acc30"] == 1.0 and o["acc30_sym"] == 1.0 and o["n_missing"] == 0
    assert o["iou3d"] == pytest.approx(1.0, abs=1e-6) and o["n_images"] == 3 * 2 * 4


def test_export_is_deterministic(world, exported, tmp_path):
    root, _ = world
    out, _ = exported
    again = tmp_path / "again"
    export_dataset(fx.gt_input(root), again, fx.OPTIONS)
    for rel in (
        "poses.jsonl",
        "gt/train.jsonl",
        "gt/test.jsonl",
        "split.json",
        "shards/train-000000.tar",
        "shards/test-000001.tar",
        "sidecar/synth.json",
    ):
        assert (out / rel).read_bytes() == (again / rel).read_bytes(), rel
    assert _frames(out) == _frames(again)


# --- the split ---------------------------------------------------------------------------------------


def _catalog(counts: dict[str, int], prefix="") -> dict[str, str]:
    return {f"{prefix}{c}_{i:03d}": c for c, n in counts.items() for i in range(n)}


def test_split_counts_disjoint_and_deterministic():
    cat = _catalog({"mug": 12, "bottle": 10, "chair": 9, "ball": 1})
    plan = draw_split(cat, seed=3)
    assert plan.evaluated_categories == ["bottle", "mug"]  # >= 10 videos
    by_cat = {}
    for v, c in plan.test.items():
        by_cat.setdefault(c, []).append(v)
    assert {c: len(v) for c, v in by_cat.items()} == {"bottle": 5, "mug": 5}
    assert set(plan.test).isdisjoint(plan.train) and set(plan.test) | set(plan.train) == set(cat)
    assert all(v in plan.train for v in cat if cat[v] in ("chair", "ball"))  # training keeps every category
    assert draw_split(cat, seed=3) == plan
    assert set(draw_split(cat, seed=4).test) != set(plan.test)
    # the test videos are the lowest-ranked of their category
    mugs = sorted((v for v in cat if cat[v] == "mug"), key=lambda v: video_rank(3, v))
    assert set(by_cat["mug"]) == set(mugs[:5])


def test_split_is_stable_when_videos_are_added():
    cat = _catalog({"mug": 10, "bottle": 10, "chair": 9})
    first = draw_split(cat, seed=0)
    prev = {"train": sorted(first.train), "test": sorted(first.test), "seed": 0}
    more = dict(cat)
    more.update(_catalog({"mug": 30, "chair": 3}, prefix="new_"))  # many new mugs; chair becomes evaluated
    second = draw_split(more, seed=0, previous=prev)
    assert set(first.test) <= set(second.test)  # every old test video kept
    assert sorted(second.kept) == sorted(first.test)
    chair_test = [v for v, c in second.test.items() if c == "chair"]
    assert len(chair_test) == 5 and set(chair_test) <= {v for v in more if v.startswith("new_chair")} | set(cat)
    # a newly evaluated category draws new videos first: 3 new chairs, then 2 trained ones (reported)
    assert sum(v.startswith("new_") for v in chair_test) == 3 and len(second.moved_from_train) == 2
    # without the previous split the 30 new mugs would have displaced some old test mugs
    fresh = draw_split(more, seed=0)
    assert not set(first.test) <= set(fresh.test)
    # rejected videos: bottle drops below 10, its test videos go back to train (reported)
    fewer = {v: c for v, c in more.items() if not (c == "bottle" and v.endswith(("_008", "_009")))}
    third = draw_split(fewer, seed=0, previous={"train": sorted(second.train), "test": sorted(second.test), "seed": 0})
    assert "bottle" not in third.evaluated_categories
    assert sorted(third.released_to_train) == sorted(v for v, c in second.test.items() if c == "bottle" and v in fewer)
    with pytest.raises(InputError, match="seed 0.*seed 1"):
        draw_split(cat, seed=1, previous=prev)


def test_re_export_after_more_videos_keeps_the_test_videos(world, tmp_path):
    root, ids = world
    out = tmp_path / "DIR"
    some = [v for v in ids if not v.endswith("_003")]  # 3 videos per category
    r1 = export_dataset(fx.gt_input(root, some), out, fx.OPTIONS)
    s1 = read_split(out / "split.json")
    assert set(s1) >= {"train", "test", "evaluated_categories", "seed", "min_videos"}
    assert r1.n_test_videos == 6 and len(s1["train"]) == 3
    r2 = export_dataset(fx.gt_input(root), out, fx.OPTIONS)
    s2 = read_split(out / "split.json")
    assert set(s1["test"]) <= set(s2["test"]) and sorted(s2["history"]["kept"]) == sorted(s1["test"])
    assert r2.n_videos == 12 and set(s2["train"]) == set(ids) - set(s2["test"])
    with pytest.raises(InputError, match="seed"):
        export_dataset(fx.gt_input(root), out, replace(fx.OPTIONS, seed=9))
    r3 = export_dataset(fx.gt_input(root), out, replace(fx.OPTIONS, seed=9, resplit=True))
    assert read_split(out / "split.json")["seed"] == 9 and r3.n_videos == 12


# --- sidecar -----------------------------------------------------------------------------------------


def test_sidecar_gives_the_dataset_pose_of_sequences_loaded_with_our_loaders(world, exported):
    root, ids = world
    out, _ = exported
    gt = fx.world_gt(root)
    sc = load_sidecar(out / "sidecar/synth.json")
    assert sc.dataset["name"] == "synth" and sc.dataset["version"] == "1"
    assert {"object_frame", "gravity", "units", "world_from_obj"} <= set(sc.conventions)
    assert "metres" in sc.conventions["units"]
    for vid in ids[:4]:
        seq = apply_sidecar(load_sequence(root, "synth", vid), sc, version="1")
        e = sc.entry(vid)
        assert e["scale"] == pytest.approx(1 / fx.RECON_SCALE) and e["status"] == "accepted"
        np.testing.assert_allclose(e["up_in_obj"], [0, 0, 1], atol=1e-6)  # objects stand upright
        for i in range(len(seq)):
            p = seq.gt_pose(i)
            g = gt[seq.image_id(i)]
            np.testing.assert_allclose(p.R, g["R"], atol=1e-6)
            np.testing.assert_allclose(p.t, g["t"], atol=1e-6)
            np.testing.assert_allclose(p.extent, g["extent"], atol=1e-6)
    seq = load_sequence(root, "synth", ids[0])
    with pytest.raises(InputError, match="version"):
        apply_sidecar(seq, sc, version="2")
    nudge = Similarity(t=[0.05, 0, 0])
    moved = replace(seq, cameras=[replace(c, cam_from_world=nudge @ c.cam_from_world) for c in seq.cameras])
    with pytest.raises(InputError, match="another release"):
        apply_sidecar(moved, sc)
    with pytest.raises(InputError, match="no sequence"):
        apply_sidecar(replace(seq, video_id="nope"), sc)


# --- errors and atomicity ----------------------------------------------------------------------------


def test_malformed_inputs_give_one_line_errors(world, tmp_path):
    root, ids = world
    seq = load_sequence(root, "synth", ids[0])
    ok = fx.gt_input(root, ids[:1])
    video = next(iter(ok.videos))
    with pytest.raises(InputError, match="must be rigid"):
        replace(video, world_from_obj=Similarity(scale=2.0))
    with pytest.raises(InputError, match="cameras for"):
        replace(video, cameras=video.cameras[:-1])
    with pytest.raises(InputError, match="extent must be 3 positive"):
        replace(video, extent=[1, 0, 1])
    with pytest.raises(InputError, match="format 'nope'"):
        ExportInput(root, "nope", fx.gt_input(root, []).dataset, [(ids[0], "mug")], []).validate()
    with pytest.raises(InputError, match="not a folder"):
        ExportInput(tmp_path / "missing", "synth", ok.dataset, [(ids[0], "mug")], []).validate()
    with pytest.raises(InputError, match="no accepted videos"):
        export_dataset(fx.gt_input(root, []), tmp_path / "empty", fx.OPTIONS)
    with pytest.raises(InputError, match="sidecar"):
        DatasetInfo("co3d/v2", "v2")
    with pytest.raises(InputError, match="test_videos"):
        ExportOptions(min_videos=5, test_videos=5).validate()
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "thesis.tex").write_text("precious")
    with pytest.raises(InputError, match="not an every9d export"):
        export_dataset(fx.gt_input(root, ids[:1]), tmp_path / "user", fx.OPTIONS)
    assert (tmp_path / "user" / "thesis.tex").read_text() == "precious"
    (tmp_path / "split").mkdir()
    (tmp_path / "split" / "split.json").write_text('{"train": [1], "test": []}')
    with pytest.raises(InputError, match="split.json: field 'train' must be a list of strings"):
        read_split(tmp_path / "split" / "split.json")
    assert len(str(seq.video_id)) > 0


def test_a_failing_video_is_reported_and_the_rest_exported(world, tmp_path):
    root, ids = world
    inp = fx.gt_input(root, ids[:3])
    videos = list(inp.videos)
    bad = replace(videos[1], frame_numbers=videos[1].frame_numbers + 1000)
    inp.videos = iter([videos[0], bad, videos[2]])
    report = export_dataset(inp, tmp_path / "DIR", replace(fx.OPTIONS, min_videos=10, test_videos=2))
    assert report.n_videos == 2 and [v for v, _ in report.failures] == [ids[1]]
    assert "frame 1000" in report.failures[0][1] and "\n" not in report.failures[0][1]
    manifest = json.loads((tmp_path / "DIR/export.json").read_text())
    assert manifest["failures"][0]["video_id"] == ids[1]
    assert {r["video_id"] for r in _frames(tmp_path / "DIR")} == {ids[0], ids[2]}


def test_an_interrupted_export_leaves_no_half_written_folder(world, exported, tmp_path):
    root, ids = world
    out, _ = exported

    def exploding(inp):
        for k, v in enumerate(inp.videos):
            if k == 3:
                raise RuntimeError("power cut")
            yield v

    before = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    inp = fx.gt_input(root)
    inp.videos = exploding(fx.gt_input(root))
    with pytest.raises(RuntimeError, match="power cut"):
        export_dataset(inp, out, fx.OPTIONS)  # the previous export stays intact
    after = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert after == before
    fresh = tmp_path / "fresh"
    inp = fx.gt_input(root)
    inp.videos = exploding(fx.gt_input(root))
    with pytest.raises(RuntimeError):
        export_dataset(inp, fresh, fx.OPTIONS)
    assert not fresh.exists()
    leftovers = [p for d in (out.parent, tmp_path) for p in d.iterdir() if ".partial-" in p.name or ".old-" in p.name]
    assert leftovers == []


def test_stats_and_export_cli_errors_are_one_line(tmp_path, capsys):
    from every9d.cli.app import main

    with pytest.raises(SystemExit) as e:
        main(["stats", str(tmp_path), "--out", str(tmp_path / "fig")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "not an every9d export folder" in err and "\n" not in err


# --- pure pieces -------------------------------------------------------------------------------------


def test_keys_escape_dots_reversibly():
    for vid in ("mug_000", "hydrant/106_12648_23157", "a.b/c.d%2E", "100%.mp4"):
        key = sample_key(vid, 42)
        assert "." not in key and parse_key(key) == (vid, 42)
        assert unescape_video_id(escape_video_id(vid)) == vid
    assert sample_key("x", 7) == "x/000007"


def test_crop_box_and_intrinsics():
    bbox = crops.mask_bbox(np.pad(np.ones((4, 10)), ((3, 5), (2, 6))))
    assert bbox == (2, 3, 12, 7)
    box = crops.square_box(bbox, 0.1)
    assert box[2] - box[0] == box[3] - box[1] == 12 and (box[0] + box[2]) / 2 == 7
    img = np.arange(20 * 20 * 3, dtype=np.uint8).reshape(20, 20, 3)
    c = crops.crop_padded(img, (-2, 15, 8, 25))
    assert c.shape == (10, 10, 3) and (c[:, :2] == 0).all() and (c[5:] == 0).all()
    assert (c[0, 2] == img[15, 0]).all()
    K = np.array([[50.0, 0.0, 31.5], [0.0, 52.0, 30.0], [0.0, 0.0, 1.0]])
    box = (10, 4, 40, 34)
    Kc = crops.crop_intrinsics(K, box, 15)
    X = np.array([[0.1, -0.05, 1.2], [-0.2, 0.1, 0.9]])
    uv = (X @ K.T)[:, :2] / X[:, 2:]
    uvc = (X @ Kc.T)[:, :2] / X[:, 2:]
    np.testing.assert_allclose(uvc, (uv - [10, 4]) * 0.5)
    d = np.array([[0.0, 0.3337, 12.5], [np.nan, 65.0, 1e-9]])
    values, scale = crops.quantize_depth(d)
    assert scale == pytest.approx(1e-3) and values[0, 0] == 0 and values[1, 0] == 0 and values[1, 2] == 1
    assert np.abs(values[0, 1:] * scale - d[0, 1:]).max() <= scale / 2


@pytest.mark.parametrize("out_side", [17, 40])
def test_resizing_keeps_the_pixel_centre_convention(out_side):
    """A blob at a known sub-pixel position lands where the K scaling says: export (PIL) and collate (torch)."""
    from every9d.export.loader import collate

    side, c = 64, np.array([23.3, 37.8])
    v, u = np.mgrid[:side, :side]
    blob = np.exp(-(((u + 0.5 - c[0]) ** 2 + (v + 0.5 - c[1]) ** 2) / (2 * 4.0**2)))
    img = np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, axis=2)
    f = out_side / side
    small = crops.resize_rgb(img, out_side)[..., 0].astype(float)
    np.testing.assert_allclose(_centroid(small), c * f, atol=0.06)
    sample = {
        "rgb": img,
        "depth": np.zeros((side, side), np.float32),
        "mask": np.zeros((side, side), bool),
        "K": np.eye(3),
        "R": np.eye(3),
        "t": [0, 0, 1],
        "extent": [1, 1, 1],
        "category": "mug",
        "symmetry": "identity",
        "key": "k/000000",
        "has_depth": False,
    }
    b = collate([sample], out_side)
    np.testing.assert_allclose(_centroid(b["rgb"][0, 0].numpy()), c * f, atol=0.06)
    np.testing.assert_allclose(b["K"][0].numpy(), np.diag([f, f, 1.0]), atol=1e-7)


def test_export_video_accepts_the_pipeline_pose(world):
    root, ids = world
    seq = load_sequence(root, "synth", ids[0])
    v = ExportVideo(
        ids[0],
        seq.category,
        1,
        ids[0],
        0.8,
        "me",
        seq.gt.world_from_obj,
        seq.gt.extent,
        seq.frame_numbers,
        seq.cameras,
        Similarity.identity(),
    )
    R, t = v.cam_from_obj(2)
    p = seq.gt_pose(2)
    np.testing.assert_allclose(R, p.R, atol=1e-12)
    np.testing.assert_allclose(t, p.t, atol=1e-12)


def test_world_alignment_recovers_the_reconstruction_world(world):
    from every9d.export.from_ground_truth import ground_truth_video
    from every9d.export.worlds import world_alignment

    root, ids = world
    seq = load_sequence(root, "synth", ids[0])
    W = fx.world_from_data(ids[0])
    video = ground_truth_video(seq, W)
    D = world_alignment(video.cameras, seq.cameras)
    assert D is not None and D.scale == pytest.approx(1 / fx.RECON_SCALE)
    np.testing.assert_allclose(D.matrix, W.inverse().matrix, atol=1e-9)
    np.testing.assert_allclose(D.matrix, video.data_world_from_world.matrix, atol=1e-9)
    # one camera badly off (a failed SfM registration): no alignment rather than a wrong one
    bad = list(video.cameras)
    bad[3] = replace(bad[3], cam_from_world=Similarity(t=[0.3, 0, 0]) @ bad[3].cam_from_world)
    assert world_alignment(bad, seq.cameras) is None
    assert world_alignment(video.cameras[:2], seq.cameras[:2]) is None


def test_the_documented_schema_is_the_written_one():
    from every9d.export.table import COLUMNS

    doc = (Path(__file__).parents[1] / "docs" / "export-format.md").read_text()
    for name, (_, _, description) in COLUMNS.items():
        assert f"| `{name}` |" in doc and description in doc, name


def test_empty_masks_and_unknown_worlds_are_exported_honestly(world, tmp_path):
    """A frame whose mask is empty has a row (no mask box, no sample); a video whose reconstruction world is
    unknown keeps reconstruction units, gets no depth and no sidecar pose."""
    import shutil

    from PIL import Image

    root, ids = world
    copy = tmp_path / "world"
    shutil.copytree(root, copy)
    mask_file = copy / ids[0] / "masks" / "000003.png"
    Image.fromarray(np.zeros(np.asarray(Image.open(mask_file)).shape, np.uint8)).save(mask_file)
    inp = fx.gt_input(copy, ids[:2])
    videos = list(inp.videos)
    inp.videos = iter([videos[0], replace(videos[1], data_world_from_world=None)])
    report = export_dataset(inp, tmp_path / "DIR", replace(fx.OPTIONS, min_videos=10))
    assert report.failures == [] and report.n_frames_without_mask == 1 and report.n_train_samples == 15
    rows = {(r["video_id"], r["frame_number"]): r for r in _frames(tmp_path / "DIR")}
    empty = rows[ids[0], 3]
    assert empty["mask_bbox"] is None and empty["shard"] is None and empty["crop_K"] is None
    assert all(r["units"] == "reconstruction" and not r["has_depth"] for (v, _), r in rows.items() if v == ids[1])
    gt = fx.world_gt(root)
    r = rows[ids[1], 0]
    np.testing.assert_allclose(np.asarray(r["t"]) / fx.RECON_SCALE, gt[f"{ids[1]}/0"]["t"], atol=1e-6)
    sc = load_sidecar(tmp_path / "DIR/sidecar/synth.json")
    assert sc.entry(ids[1])["world_from_obj"] is None
    with pytest.raises(InputError, match="unknown"):
        apply_sidecar(load_sequence(copy, "synth", ids[1]), sc)
    from every9d.export.loader import ShardDataset

    samples = {s["key"]: s for s in ShardDataset(tmp_path / "DIR", "train", shuffle=False)}
    assert sample_key(ids[0], 3) not in samples and len(samples) == 15
    no_depth = samples[sample_key(ids[1], 0)]
    assert no_depth["has_depth"] is False and no_depth["depth_scale"] is None and not no_depth["depth"].any()


def test_splat_depth_keeps_the_nearest_point_per_pixel():
    from every9d.export.crops import splat_depth

    K = np.array([[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]])
    pts = np.array(
        [
            [0.0, 0.0, 2.0],  # the centre pixel (4, 4)
            [0.01, 0.01, 1.5],  # the same pixel, nearer: wins
            [0.2, 0.0, 1.0],  # pixel (6, 4)
            [0.0, 0.0, -1.0],  # behind the camera
            [5.0, 0.0, 1.0],  # outside the crop
            [np.nan, 0.0, 1.0],
        ]
    )
    d = splat_depth(pts, K, 8)
    assert d.shape == (8, 8) and d.dtype == np.float32
    assert d[4, 4] == pytest.approx(1.5) and d[4, 6] == pytest.approx(1.0)
    assert np.count_nonzero(d) == 2
    assert not splat_depth(np.zeros((0, 3)), K, 8).any()


def test_frames_without_dataset_depth_get_the_reconstructions_sparse_depth(world, tmp_path):
    """Where a video has no depth of its own (SfM on phone clips), each sample's depth is its
    reconstruction's points seen by the frame's camera, marked sparse: a pixel's depth, backprojected
    through the crop's intrinsics, lands on the object's surface."""
    from every9d.export.loader import ShardDataset

    root, ids = world
    inp = fx.gt_input(root, ids[:2])
    videos = list(inp.videos)
    v = videos[1]
    rng = np.random.default_rng(0)
    # points on the box's surface in the object frame, carried to the reconstruction world
    u = rng.uniform(-0.5, 0.5, (4000, 3))
    axis = rng.integers(0, 3, 4000)
    u[np.arange(4000), axis] = np.sign(rng.uniform(-1, 1, 4000)) * 0.5
    obj = u * v.extent
    world = obj @ v.world_from_obj.R.T + v.world_from_obj.t
    inp.videos = iter([videos[0], replace(v, data_world_from_world=None, depth_points=world)])
    report = export_dataset(inp, tmp_path / "DIR", replace(fx.OPTIONS, min_videos=10))
    assert report.failures == []
    rows = {(r["video_id"], r["frame_number"]): r for r in _frames(tmp_path / "DIR")}
    assert {r["depth_kind"] for (vid, _), r in rows.items() if vid == ids[1] and r["shard"]} == {"sparse"}
    assert {r["depth_kind"] for (vid, _), r in rows.items() if vid == ids[0] and r["shard"]} == {"dense"}
    samples = {s["key"]: s for s in ShardDataset(tmp_path / "DIR", "train", shuffle=False)}
    checked = 0
    for k, f in enumerate(v.frame_numbers[:4]):
        s = samples[sample_key(ids[1], int(f))]
        assert s["has_depth"] and s["depth_kind"] == "sparse"
        depth = np.asarray(s["depth"], float).reshape(s["depth"].shape[-2:])
        vv, uu = np.nonzero(depth)
        assert len(vv) >= 20 and (depth > 0).mean() < 0.9  # sparse: many pixels unknown
        z = depth[vv, uu]
        rays = np.linalg.solve(np.asarray(s["K"], float), np.stack([uu + 0.5, vv + 0.5, np.ones_like(z)]))
        cam_pts = (rays * z).T
        cam = v.cameras[k]
        in_world = (cam_pts - cam.t) @ cam.R  # world = R^T (x - t)
        in_obj = (in_world - v.world_from_obj.t) @ v.world_from_obj.R
        # on the surface: the largest normalised coordinate is a face (0.5), within a pixel's footprint
        face = np.abs(in_obj / v.extent).max(axis=1)
        assert np.median(np.abs(face - 0.5)) < 0.05, face
        checked += 1
    assert checked == 4


def test_a_pool_of_workers_writes_the_same_export_and_reports_the_same_failures(world, tmp_path, monkeypatch):
    """Two worker processes (real spawned ones) give the one-process export file for file, with a
    failing video in the middle reported in its place (tasks of two videos, so several are in flight)."""
    import importlib

    monkeypatch.setattr(importlib.import_module("every9d.export.dataset"), "POOL_CHUNK", 2)
    root, ids = world
    assert len(ids) >= 5

    def run(workers: int) -> tuple[Path, object]:
        inp = fx.gt_input(root)
        videos = list(inp.videos)
        videos[2] = replace(videos[2], frame_numbers=videos[2].frame_numbers + 1000)
        inp.videos = iter(videos)
        out = tmp_path / f"w{workers}"
        return out, export_dataset(inp, out, replace(fx.OPTIONS, workers=workers))

    one, r1 = run(1)
    two, r2 = run(2)
    assert r1.failures == r2.failures and [v for v, _ in r1.failures] == [ids[2]]
    assert r1.n_frames == r2.n_frames > 0
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    for rel in files:
        if rel.name == "export.json":  # names the options, workers included
            continue
        assert (one / rel).read_bytes() == (two / rel).read_bytes(), rel


def test_export_workers_option_is_checked(world, tmp_path):
    root, _ = world
    with pytest.raises(InputError, match="workers"):
        export_dataset(fx.gt_input(root), tmp_path / "DIR", replace(fx.OPTIONS, workers=0))
