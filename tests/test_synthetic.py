"""The synthetic world: determinism, exact ground truth, rules-conformant geometry, bad videos, loader."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from every9d.data.synthetic import (
    BAD_KINDS,
    CATEGORIES,
    SynthConfig,
    generate_video,
    generate_world,
    make_object,
    plan_videos,
)
from every9d.data.synthetic.layout import list_sequences, load_sequence
from every9d.data.synthetic.scene import OrbitConfig, orbit_cameras
from every9d.errors import InputError
from every9d.geometry import Similarity

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("embreex")

TINY = SynthConfig(
    categories=("mug", "chair", "car automobile", "knife", "bottle"),
    videos_per_category=2,
    frames=6,
    size=64,
    seed=3,
    n_bad=3,
    progress=False,
)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "world"
    ids = generate_world(out, TINY)
    assert ids == list_sequences(out)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _gt(root: Path) -> dict[str, dict]:
    return {r["image_id"]: r for r in map(json.loads, (root / "gt.jsonl").read_text().splitlines())}


def _good_ids(root: Path) -> list[str]:
    return [v["video_id"] for v in json.loads((root / "world.json").read_text())["videos"] if "bad" not in v]


# ------------------------------------------------------------------------------------ determinism


def test_same_seed_same_bytes_different_seed_different(world, tmp_path):
    again = generate_world(tmp_path / "again", TINY)
    a, b = _files(world), _files(tmp_path / "again")
    assert a.keys() == b.keys() and len(a) > 10 * 6 * 3
    assert [k for k in a if a[k] != b[k]] == []
    other = tmp_path / "other"
    generate_world(other, SynthConfig(**{**TINY.__dict__, "seed": 4}))
    c = _files(other)
    assert c["gt.jsonl"] != a["gt.jsonl"]
    assert c[f"{again[0]}/images/000000.jpg"] != a[f"{again[0]}/images/000000.jpg"]


def test_videos_are_independent_of_each_other(world, tmp_path):
    """A video generated alone (from its (seed, index)) has exactly the bytes it has in the world."""
    spec = plan_videos(TINY)[7]
    generate_video(tmp_path, spec, TINY)
    alone, inworld = _files(tmp_path / spec.video_id), _files(world / spec.video_id)
    assert alone == inworld


def test_parallel_workers_write_the_same_world(tmp_path):
    cfg = SynthConfig(
        categories=("apple", "book"), videos_per_category=1, frames=3, size=32, n_bad=0, seed=9, progress=False
    )
    generate_world(tmp_path / "serial", cfg)
    generate_world(tmp_path / "parallel", SynthConfig(**{**cfg.__dict__, "workers": 2}))
    assert _files(tmp_path / "serial") == _files(tmp_path / "parallel")


def test_output_folder_rules(world, tmp_path):
    with pytest.raises(InputError, match="not empty"):
        generate_world(world, TINY)
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="no world.json"):
        generate_world(tmp_path / "stuff", SynthConfig(**{**TINY.__dict__, "overwrite": True}))
    assert (tmp_path / "stuff" / "keep.txt").exists()
    with pytest.raises(InputError, match="categories"):
        generate_world(tmp_path / "x", SynthConfig(categories=("mug", "unicorn")))
    with pytest.raises(InputError, match="n_bad"):
        generate_world(tmp_path / "y", SynthConfig(categories=("mug",), videos_per_category=2, n_bad=3))


# ------------------------------------------------------------------------------------ categories and rules


def test_categories_have_rules_and_cover_every_symmetry_kind():
    from every9d.orientation.rules import rule_for
    from every9d.orientation.symmetry import group_for

    assert len(CATEGORIES) >= 12
    for c in CATEGORIES:
        assert c in rule_for(c).categories, c  # spelled exactly as in the paper's rules
    kinds = {group_for(c).kind for c in CATEGORIES}
    assert kinds == {"identity", "C2", "D2", "Cinf", "Cinf+flip", "SO3"}


@pytest.mark.parametrize("category", CATEGORIES)
def test_instances_vary_and_box_is_tight_and_centred(category):
    objs = [make_object(category, np.random.default_rng(s)) for s in range(4)]
    ext = np.array([o.extent for o in objs])
    assert np.all(np.ptp(ext, axis=0) / ext.mean(axis=0) > 0.02), ext  # proportions differ on every axis
    for o in objs:
        v = np.asarray(o.mesh.vertices)
        assert np.allclose(v.max(axis=0), o.extent / 2, rtol=0, atol=1e-12) and np.allclose(
            v.min(axis=0), -o.extent / 2, rtol=0, atol=1e-12
        )
        assert len(o.face_material) == len(o.mesh.faces) and o.face_material.max() < len(o.materials)
        R = o.rest_rotation
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_part_variation_within_a_family():
    chairs = [make_object("chair", np.random.default_rng(s)).params for s in range(12)]
    assert len({c["legs"] for c in chairs}) >= 3 and {c["armrests"] for c in chairs} == {True, False}
    mugs = [make_object("mug", np.random.default_rng(s)).params for s in range(6)]
    assert np.ptp([m["handle_squareness"] for m in mugs]) > 1.0
    cars = [make_object("car automobile", np.random.default_rng(s)).params for s in range(12)]
    assert len({c["kind"] for c in cars}) >= 3


def _material_centroid(o, pick) -> np.ndarray:
    ids = [k for k, m in enumerate(o.materials) if pick(m)]
    faces = np.isin(o.face_material, ids)
    assert faces.any()
    return np.asarray(o.mesh.triangles_center)[faces].mean(axis=0)


def _material_vertices(o, pick) -> np.ndarray:
    ids = [k for k, m in enumerate(o.materials) if pick(m)]
    faces = np.asarray(o.mesh.faces)[np.isin(o.face_material, ids)]
    return np.asarray(o.mesh.vertices)[np.unique(faces)]


@pytest.mark.parametrize("seed", range(3))
def test_geometry_follows_the_orientation_rules(seed):
    rng = lambda: np.random.default_rng(seed)  # noqa: E731
    car = make_object("car automobile", rng())
    head = _material_centroid(car, lambda m: m.color == (0.97, 0.97, 0.92))
    tail = _material_centroid(car, lambda m: m.color == (0.85, 0.05, 0.05))
    assert head[1] < -0.4 * car.extent[1] and tail[1] > 0.4 * car.extent[1]  # BACK = move backward

    mug = make_object("mug", rng())
    v = np.asarray(mug.mesh.vertices)
    assert v[:, 1].max() - 0 > -v[:, 1].min() - 1e-9 or mug.extent[1] > mug.extent[0]  # handle sticks out along y
    far_back = v[v[:, 1] > v[:, 1].max() - 0.005]
    assert np.all(np.abs(far_back[:, 0]) < 0.01)  # the farthest +y points are the handle, centred in x

    chair = make_object("chair", rng())
    v = np.asarray(chair.mesh.vertices)
    top = v[v[:, 2] > v[:, 2].max() - 0.05]
    assert top[:, 1].mean() > 0.1 * chair.extent[1]  # backrest at BACK (user backward)

    shoe = make_object("shoe", rng())
    v = np.asarray(shoe.mesh.vertices)
    assert v[v[:, 2] > v[:, 2].max() - 0.01][:, 1].mean() > 0  # ankle collar at the heel (+y)

    laptop = make_object("laptop computer", rng())
    v = np.asarray(laptop.mesh.vertices)
    assert v[v[:, 2] > v[:, 2].max() - 0.01][:, 1].mean() > 0  # screen top toward BACK (away from user)

    knife = make_object("knife", rng())
    steel = _material_centroid(knife, lambda m: m.color == (0.78, 0.79, 0.8))
    assert steel[2] > 0  # blade toward TOP (function)
    blade = _material_vertices(knife, lambda m: m.color == (0.78, 0.79, 0.8))
    handle = _material_vertices(knife, lambda m: m.pattern in ("wood", "noise") and m.color != (0.78, 0.79, 0.8))
    assert blade[:, 1].min() < handle[:, 1].min() - 0.003  # cutting edge toward -y (the object)
    assert abs(blade[:, 1].max() - handle[:, 1].max()) < 1e-3  # spine (+y, away from the object) flush with the handle

    banana = make_object("banana", rng())
    v = np.asarray(banana.mesh.vertices)
    mid = v[np.abs(v[:, 2]) < 0.1 * banana.extent[2]]
    ends = v[np.abs(v[:, 2]) > 0.4 * banana.extent[2]]
    assert ends[:, 1].mean() > mid[:, 1].mean() + 0.005  # ends bend away from the user (+y)
    stem = _material_centroid(banana, lambda m: m.color == (0.45, 0.42, 0.2))
    assert stem[2] > 0.4 * banana.extent[2]  # TOP = stem upward

    book = make_object("book", rng())
    cover = _material_centroid(book, lambda m: len(m.decals) > 0)  # front, back covers and spine
    assert cover[0] < -0.05 * book.extent[0]  # the spine is at -x (LEFT of a reader facing the cover is +x)


def _hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    return max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())


@pytest.mark.parametrize(
    "category,turns",
    [
        ("suitcase", ["z"]),
        ("spatula", ["z"]),
        ("chopping board", ["x", "y", "z"]),
    ],
)
def test_discrete_symmetries_hold_geometrically(category, turns):
    from every9d.data.synthetic.shapes import rot

    for s in range(3):
        o = make_object(category, np.random.default_rng(s))
        v = np.asarray(o.mesh.vertices)
        for ax in turns:
            assert _hausdorff(v, v @ rot(ax, 180.0).T) < 1e-6 * max(1, o.extent.max()) + 1e-9
        # and not a bigger symmetry: a quarter turn about top changes the shape
        assert _hausdorff(v, v @ rot("z", 90.0).T) > 0.01


@pytest.mark.parametrize("category", ["bottle", "bowl"])
def test_continuous_symmetry_about_top(category):
    from every9d.data.synthetic.shapes import rot

    o = make_object(category, np.random.default_rng(0))
    mesh = o.mesh
    pts = trimesh.sample.sample_surface(mesh, 2000, seed=1)[0]
    for ang in (23.0, 77.0, 140.0):
        q = pts @ rot("z", ang).T
        d = np.abs(trimesh.proximity.signed_distance(mesh, q))
        assert np.quantile(d, 0.99) < 0.01 * o.extent.max()


# ------------------------------------------------------------------------------------ exact ground truth


def test_world_files_and_gt_cover_every_frame(world):
    w = json.loads((world / "world.json").read_text())
    gt = _gt(world)
    assert len(gt) == sum(v["n_frames"] for v in w["videos"]) == 10 * 6
    assert sorted(v.get("bad") for v in w["videos"] if "bad" in v) == sorted(BAD_KINDS)
    for v in w["videos"]:
        for i in range(v["n_frames"]):
            rec = gt[f"{v['video_id']}/{i}"]
            assert rec["category"] == v["category"] and np.shape(rec["R"]) == (3, 3) and len(rec["t"]) == 3


def test_gt_jsonl_equals_cameras_composed_with_world_from_obj(world):
    gt = _gt(world)
    for vid in list_sequences(world):
        seq = load_sequence(world, vid)
        per_frame = seq.meta.get("world_from_obj_per_frame")
        for i in range(len(seq)):
            rec = gt[seq.image_id(i)]
            wfo = per_frame[i] if per_frame else seq.gt.world_from_obj
            T = seq.cameras[i].cam_from_world @ wfo
            assert np.allclose(rec["R"], T.R, rtol=0, atol=1e-9) and np.allclose(rec["t"], T.t, rtol=0, atol=1e-9)
            assert np.allclose(rec["extent"], seq.gt.extent)


def _obj_points_from_depth(seq, i, wfo: Similarity):
    """Object-frame points of the mask pixels (unprojected depth), and their pixel indices."""
    mask, depth = seq.mask(i) > 0.5, seq.depth(i)
    cam = seq.cameras[i]
    vv, uu = np.nonzero(mask & (depth > 0))
    pts_w = cam.unproject(np.stack([uu + 0.5, vv + 0.5], 1), depth[vv, uu])
    return wfo.inverse().apply(pts_w), (vv, uu)


def test_depth_of_mask_pixels_lies_on_the_canonical_mesh(world):
    """Ray-cast self-consistency: every object pixel, unprojected with its depth and the GT pose, is on
    the canonical mesh (up to the 16-bit depth quantisation); a 5-degree pose error would not be."""
    for vid in _good_ids(world):
        seq = load_sequence(world, vid)
        mesh = trimesh.load(seq.meta["object_mesh"], process=False)
        scale = json.loads((world / vid / "cameras.json").read_text())["depth_scale"]
        for i in (0, len(seq) - 1):
            pts, _ = _obj_points_from_depth(seq, i, seq.gt.world_from_obj)
            assert len(pts) > 30
            d = np.abs(trimesh.proximity.signed_distance(mesh, pts))
            assert np.quantile(d, 0.98) < 1.5 / scale + 1e-4 * seq.gt.extent.max(), (vid, i, np.quantile(d, 0.98))
            # the test has teeth: a slightly wrong pose puts the points off the surface
            wrong = seq.gt.world_from_obj @ Similarity(R=_tilt(5.0), t=np.zeros(3), dst="obj", src="obj")
            pts_w, _ = _obj_points_from_depth(seq, i, wrong)
            d_w = np.abs(trimesh.proximity.signed_distance(mesh, pts_w))
            assert np.quantile(d_w, 0.9) > 3 * np.quantile(d, 0.98)


def _tilt(deg):
    """A rotation about a horizontal axis (no symmetry of any family keeps the mesh fixed under it)."""
    from every9d.geometry.rotations import rotation_about

    return rotation_about(np.array([1.0, 1.0, 0.0]), np.radians(deg))


def _mask_hit_fraction(seq, verts_obj: np.ndarray, wfo: Similarity, depth_scale: float) -> float:
    """Fraction of visible vertices (pixel depth within a pixel footprint of the vertex's z) that
    project inside the (1-pixel dilated) mask, pooled over the video's frames."""
    from scipy.ndimage import binary_dilation

    verts_w = wfo.apply(verts_obj)
    hits = []
    for i in range(len(seq)):
        cam = seq.cameras[i]
        uv, z = cam.project(verts_w)
        ok = cam.in_image(uv) & (z > 0)
        px = np.floor(uv[ok]).astype(int)
        depth = seq.depth(i)[px[:, 1], px[:, 0]]
        visible = np.abs(depth - z[ok]) < z[ok] / cam.K[0, 0] + 3.0 / depth_scale
        m = binary_dilation(seq.mask(i) > 0.5)
        hits.append(m[px[visible, 1], px[visible, 0]])
    return float(np.concatenate(hits).mean())


def test_visible_mesh_vertices_project_into_the_mask(world):
    for vid in _good_ids(world):
        seq = load_sequence(world, vid)
        verts = np.asarray(trimesh.load(seq.meta["object_mesh"], process=False).vertices)
        scale = json.loads((world / vid / "cameras.json").read_text())["depth_scale"]
        assert _mask_hit_fraction(seq, verts, seq.gt.world_from_obj, scale) > 0.97, vid
        # a pose off by a third of the object's size fails
        off = Similarity(R=np.eye(3), t=np.array([0.35, 0.0, 0.0]) * seq.gt.extent.max(), dst="world", src="world")
        assert _mask_hit_fraction(seq, verts, off @ seq.gt.world_from_obj, scale) < 0.8, vid


def test_object_mesh_file_matches_extent(world):
    for vid in list_sequences(world):
        seq = load_sequence(world, vid)
        v = np.asarray(trimesh.load(seq.meta["object_mesh"], process=False).vertices)
        assert np.allclose(v.max(axis=0) - v.min(axis=0), seq.gt.extent, rtol=0, atol=1e-11)
        assert np.allclose((v.max(axis=0) + v.min(axis=0)) / 2, 0, rtol=0, atol=1e-11)


def test_object_rests_on_the_ground(world):
    for vid in _good_ids(world):
        seq = load_sequence(world, vid)
        v = seq.gt.world_from_obj.apply(np.asarray(trimesh.load(seq.meta["object_mesh"], process=False).vertices))
        assert abs(v[:, 2].min()) < 1e-9


# ------------------------------------------------------------------------------------ bad videos


def _bad(world) -> dict[str, str]:
    return {v["bad"]: v["video_id"] for v in json.loads((world / "world.json").read_text())["videos"] if "bad" in v}


def test_multiple_objects_video_has_a_second_object_in_the_mask(world):
    from scipy.ndimage import label

    seq = load_sequence(world, _bad(world)["multiple_objects"])
    assert seq.meta["bad"] == "multiple_objects"
    two_parts, outside = 0, []
    for i in range(len(seq)):
        lab, n = label(seq.mask(i) > 0.5)
        sizes = np.bincount(lab.ravel())[1:]
        two_parts += int(np.sum(sizes >= 5) >= 2)
        pts, _ = _obj_points_from_depth(seq, i, seq.gt.world_from_obj)
        outside.append(np.mean(np.any(np.abs(pts) > seq.gt.extent / 2 * 1.05 + 1e-3, axis=1)))
    assert two_parts >= len(seq) // 2
    assert np.mean(outside) > 0.15  # many mask pixels are not on the annotated object


def test_moving_object_video_has_inconsistent_world_poses(world):
    seq = load_sequence(world, _bad(world)["moving_object"])
    gt = _gt(world)

    def world_from_obj(i):
        rec = gt[seq.image_id(i)]
        return seq.cameras[i].world_from_cam @ Similarity(
            R=np.array(rec["R"]), t=np.array(rec["t"]), dst="cam", src="obj"
        )

    a, b = world_from_obj(0), world_from_obj(len(seq) - 1)
    ang = np.degrees(np.arccos(np.clip((np.trace(a.R.T @ b.R) - 1) / 2, -1, 1)))
    assert ang > 20 or np.linalg.norm(a.t - b.t) > 0.2 * seq.gt.extent.max()
    for vid in _good_ids(world)[:2]:  # static videos: one world pose for all frames
        s = load_sequence(world, vid)
        recs = [gt[s.image_id(i)] for i in range(len(s))]
        ws = [
            s.cameras[i].world_from_cam @ Similarity(R=np.array(r["R"]), t=np.array(r["t"]), dst="cam", src="obj")
            for i, r in enumerate(recs)
        ]
        assert all(np.allclose(w.R, ws[0].R, atol=1e-8) and np.allclose(w.t, ws[0].t, atol=1e-8) for w in ws)


def test_heavy_noise_video_is_noisy(world):
    from scipy.ndimage import uniform_filter

    def hf(img):
        x = img.astype(np.float64)
        return np.abs(x - uniform_filter(x, size=(3, 3, 1))).mean()

    noisy = load_sequence(world, _bad(world)["heavy_noise"])
    goods = [load_sequence(world, v) for v in _good_ids(world)]
    assert hf(noisy.image(0)) > 1.8 * max(hf(g.image(0)) for g in goods)
    m, d = noisy.mask(0) > 0.5, noisy.depth(0)
    assert np.mean(d[m] == 0) > 0.1  # depth dropouts
    for g in goods:  # clean videos: every object pixel has a depth
        assert np.all(g.depth(0)[g.mask(0) > 0.5] > 0)


# ------------------------------------------------------------------------------------ cameras


@pytest.mark.parametrize("seed", range(6))
def test_orbit_is_hand_held_and_keeps_the_object_in_view(seed):
    rng = np.random.default_rng(seed)
    cfg = OrbitConfig()
    cams, summary = orbit_cameras(rng, np.array([0.1, -0.2, 0.3]), 0.3, 40, 96, 96, cfg)
    assert cfg.elevation[0] <= summary["elevation_deg"] <= cfg.elevation[1]
    rng_cov = cfg.coverage_partial if summary["partial"] else cfg.coverage_full
    assert rng_cov[0] <= summary["coverage_deg"] <= rng_cov[1]
    for c in cams:
        uv, z = c.project(np.array([[0.1, -0.2, 0.3]]))
        assert z[0] > 0 and np.all(np.abs(uv[0] - 48) < 0.2 * 96)
        right = c.R[0]  # camera +x in world coordinates: nearly horizontal (small roll)
        assert abs(right[2]) < np.sin(np.radians(2 * cfg.roll_jitter + 3))
    centers = np.array([c.center for c in cams])
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    assert steps.max() < 4 * np.median(steps)  # smooth: no jumps


# ------------------------------------------------------------------------------------ loader


def test_loader_round_trip(world):
    from PIL import Image

    for vid in list_sequences(world):
        seq = load_sequence(world, vid)
        obj = json.loads((world / vid / "object.json").read_text())
        cams = json.loads((world / vid / "cameras.json").read_text())
        assert seq.category == obj["category"] and len(seq) == TINY.frames
        assert ("bad" in seq.meta) == ("bad" in obj) and seq.meta.get("bad") == obj.get("bad")
        assert Path(seq.meta["object_mesh"]).is_file()
        assert np.allclose(seq.gt.world_from_obj.R, obj["world_from_obj"]["R"]) and np.allclose(
            seq.gt.extent, obj["extent"]
        )
        i = 2
        img = seq.image(i)
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert np.array_equal(img, np.asarray(Image.open(world / vid / cams["frames"][i]["image"])))
        m = seq.mask(i)
        assert m.dtype == np.float32 and set(np.unique(m)) <= {0.0, 1.0}
        raw = np.asarray(Image.open(world / vid / cams["frames"][i]["depth"]))
        assert np.allclose(seq.depth(i), raw / cams["depth_scale"])
        assert np.allclose(seq.cameras[i].K, cams["frames"][i]["K"]) and np.allclose(
            seq.cameras[i].t, cams["frames"][i]["t"]
        )


def _copy_video(world: Path, dst: Path, vid: str) -> Path:
    dst.mkdir()
    shutil.copy(world / "world.json", dst / "world.json")
    shutil.copytree(world / vid, dst / vid)
    return dst


def test_loader_is_lazy_and_names_missing_frame_files(world, tmp_path):
    vid = _good_ids(world)[0]
    root = _copy_video(world, tmp_path / "w", vid)
    seq = load_sequence(root, vid)
    (root / vid / "images" / "000003.jpg").unlink()  # after loading: only reading that frame fails
    seq.image(2)
    with pytest.raises(InputError, match=rf"sequence {vid}: .*000003\.jpg"):
        seq.image(3)
    with pytest.raises(InputError, match=rf"sequence {vid}: .*000003\.jpg"):
        load_sequence(root, vid)


@pytest.mark.parametrize(
    "case", ["unknown_category", "frame_count", "bad_json", "bad_rotation", "missing_field", "not_listed"]
)
def test_loader_errors_name_sequence_and_file(world, tmp_path, case):
    vid = _good_ids(world)[0]
    root = _copy_video(world, tmp_path / "w", vid)
    obj_p, cam_p, _world_p = root / vid / "object.json", root / vid / "cameras.json", root / "world.json"
    if case == "unknown_category":
        d = json.loads(obj_p.read_text())
        d["category"] = "unicorn"
        obj_p.write_text(json.dumps(d))
        expect = "object.json"
    elif case == "frame_count":
        d = json.loads(cam_p.read_text())
        d["frames"] = d["frames"][:-1]
        cam_p.write_text(json.dumps(d))
        expect = "cameras.json"
    elif case == "bad_json":
        cam_p.write_text('{"frames": [')
        expect = "cameras.json"
    elif case == "bad_rotation":
        d = json.loads(obj_p.read_text())
        d["world_from_obj"]["R"] = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]
        obj_p.write_text(json.dumps(d))
        expect = "object.json"
    elif case == "missing_field":
        d = json.loads(obj_p.read_text())
        del d["extent"]
        obj_p.write_text(json.dumps(d))
        expect = "object.json"
    else:
        with pytest.raises(InputError, match="world.json"):
            load_sequence(root, "nope_000")
        return
    with pytest.raises(InputError) as exc:
        load_sequence(root, vid)
    assert vid in str(exc.value) and expect in str(exc.value)


def test_world_index_is_parsed_once_per_file_version(world, tmp_path, monkeypatch):
    """Loading N videos must not parse world.json N times (O(N^2) over a dataset pass), and a rewritten
    world.json is seen at once."""
    from every9d.data.synthetic import layout

    vid = _good_ids(world)[0]
    root = _copy_video(world, tmp_path / "w", vid)
    parses = []
    parse = layout._parse_world
    monkeypatch.setattr(layout, "_parse_world", lambda path: parses.append(path) or parse(path))
    layout._world_cached.cache_clear()
    for _ in range(5):
        assert load_sequence(root, vid).video_id == vid
    assert vid in list_sequences(root) and len(parses) == 1
    doc = json.loads((root / "world.json").read_text())
    doc["videos"] = [v for v in doc["videos"] if v["video_id"] != vid]
    (root / "world.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="not listed"):
        load_sequence(root, vid)
    assert len(parses) == 2


def test_list_sequences_errors(tmp_path):
    with pytest.raises(InputError, match="world.json"):
        list_sequences(tmp_path)
    (tmp_path / "world.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match="format"):
        list_sequences(tmp_path)


# ------------------------------------------------------------------------------------ CLI


def test_cli_synth(tmp_path, capsys):
    from every9d.cli.app import main

    out = tmp_path / "cli"
    with pytest.raises(SystemExit) as ok:
        main(
            [
                "synth",
                "--out",
                str(out),
                "--categories",
                "apple,ball",
                "--videos-per-category",
                "1",
                "--frames",
                "2",
                "--size",
                "24",
                "--n-bad",
                "0",
                "--seed",
                "5",
            ]
        )
    assert ok.value.code in (0, None)
    assert list_sequences(out) == ["apple_000", "ball_000"]
    assert len(_gt(out)) == 4
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "bad"), "--categories", "unicorn"])
    assert exc.value.code == 2
    assert "unicorn" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ given objects


def test_sampled_texture_colours_the_nearest_sample_times_the_tint():
    from every9d.data.synthetic.shapes import Material, SampledTexture, shade_material

    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    tex = SampledTexture(pts, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    m = Material((0.5, 1.0, 1.0), "plain", contrast=0.0, texture=tex)
    col = shade_material(m, np.array([[0.1, 0.2, 0.0], [0.9, -0.1, 0.0]]), grain_default=0.01)
    np.testing.assert_allclose(col, [[0.5, 0.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="SampledTexture"):
        SampledTexture(pts, np.zeros((3, 3)))


def test_a_given_object_and_pose_are_rendered_and_recorded(tmp_path):
    """generate_video with `obj` and `pose0` (a real mesh's path, benchmarks/real_meshes.py): its
    texture is what the frames show and the ground truth is the given pose, not a procedural one."""
    from every9d.data.synthetic.families import ObjectModel
    from every9d.data.synthetic.scene import pose_matrix
    from every9d.data.synthetic.shapes import Material, SampledTexture, rot
    from every9d.data.synthetic.world import VideoSpec, write_world_index

    box = trimesh.creation.box(extents=(0.4, 0.3, 0.2))
    pts, _ = trimesh.sample.sample_surface(box, 20000, seed=0)
    colours = np.where((pts[:, 2] > 0)[:, None], [0.9, 0.1, 0.1], [0.1, 0.1, 0.9])  # red top, blue bottom
    mat = Material((1.0, 1.0, 1.0), "plain", contrast=0.0, texture=SampledTexture(pts, colours))
    obj = ObjectModel("book", box, np.zeros(len(box.faces), dtype=np.int32), [mat], np.eye(3))
    R = rot("x", 180.0)  # upside down: the blue side faces the cameras
    pose0 = pose_matrix(R, (0.0, 0.0, 0.1))
    cfg = SynthConfig(categories=(), frames=3, size=64, seed=5, n_bad=0, clutter=False, progress=False)
    spec = VideoSpec(0, "book_000", "book", None)
    entry, records = generate_video(tmp_path, spec, cfg, obj=obj, pose0=pose0)
    write_world_index(tmp_path, cfg, [(entry, records)])
    seq = load_sequence(tmp_path, "book_000")
    np.testing.assert_allclose(seq.gt.world_from_obj.R, R, atol=1e-9)
    rgb = np.concatenate([seq.image(i)[seq.mask(i) > 0.5] for i in range(len(seq))]).astype(float)
    assert rgb[:, 2].mean() > 2.0 * rgb[:, 0].mean()  # blue seen from above, hardly any red
