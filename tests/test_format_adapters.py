"""Adapters of the paper's comparison benchmarks, on fixtures written in each benchmark's own file format.

Each fixture starts from a known every9d pose (OpenCV cam_from_obj, LEFT/BACK/TOP) and writes it the
way the benchmark defines its quantities (PASCAL3D+'s camera centre from azimuth/elevation, BOP's
model-to-camera transform, Objectron's keypoint order in the ARKit camera, Orient Anything's angles),
with independent code here; the adapter must give the pose back."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from every9d.errors import InputError
from every9d.formats import bop, imagenet3d, objectron, orient_anything
from every9d.geometry.box import box_corners
from every9d.geometry.rotations import random_rotations, rotation_about


def degrees_between(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


# ---- ImageNet3D / PASCAL3D+ ------------------------------------------------------------------------------
def pascal_camera_center(az, el, d=1.0):
    """PASCAL3D+'s definition: the camera centre in CAD coordinates (it looks at the origin, +z up)."""
    return d * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])


@pytest.mark.parametrize("az,el", [(0.0, 0.0), (np.pi / 2, 0.0), (np.pi, 0.3), (-0.7, 0.5), (2.0, -0.4)])
def test_pascal_viewpoint_looks_at_the_object_from_its_camera_centre(az, el):
    R = imagenet3d.cam_from_obj(az, el, 0.0)
    C = pascal_camera_center(az, el)
    np.testing.assert_allclose(R @ -C, [0, 0, 1], atol=1e-12)  # the object origin lies straight ahead
    up_in_image = R @ np.array([0.0, 0, 1])  # CAD +z (TOP) points up in the image: negative y, no x
    assert abs(up_in_image[0]) < 1e-12 and up_in_image[1] < 0


def test_pascal_azimuth_zero_sees_the_front_and_ninety_the_left():
    front = imagenet3d.cam_from_obj(0.0, 0.0, 0.0)
    np.testing.assert_allclose(front, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)  # LEFT right, BACK away
    side = imagenet3d.cam_from_obj(np.pi / 2, 0.0, 0.0)
    np.testing.assert_allclose(side[:, 0], [0, 0, -1], atol=1e-12)  # the object's LEFT faces the camera
    tilted = imagenet3d.cam_from_obj(0.0, 0.0, 0.4)  # theta turns the image about the optical axis only
    np.testing.assert_allclose(tilted[2], front[2], atol=1e-12)


def write_imagenet3d(root: Path, cate: str, name: str, objects: list[dict]) -> None:
    (root / "annotations" / cate).mkdir(parents=True, exist_ok=True)
    arr = np.empty(len(objects), dtype=object)
    arr[:] = objects
    np.savez(root / "annotations" / cate / f"{name}.npz", annotations=arr)


def test_imagenet3d_annotations_round_trip(tmp_path):
    Rs = random_rotations(3, 7)
    objs = []
    for R in Rs:
        az, el, th = imagenet3d.viewpoint_from_cam_from_obj(R)
        objs.append(
            {
                "azimuth": float(az),
                "elevation": float(el),
                "theta": float(th),
                "distance": 5.0,
                "object_status": "status_good",
                "bbox": np.array([1, 2, 30, 40]),
                "cad_index": 1,
            }
        )
    objs.append({"azimuth": 0.1, "elevation": 0.2, "theta": 0.0, "distance": 0.0, "object_status": "status_good"})
    objs.append({"azimuth": 0.1, "elevation": 0.2, "theta": 0.0, "distance": 3.0, "object_status": "status_bad"})
    write_imagenet3d(tmp_path, "chair", "n03001627_17", objs)
    write_imagenet3d(tmp_path, "zebra_crossing_sign", "n1_1", objs[:1])
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "chair_imagenet_val.txt").write_text("n03001627_17\n")
    conv = imagenet3d.read_imagenet3d(tmp_path)
    recs = {r["image_id"]: r for r in conv.records}
    assert sorted(recs) == ["n03001627_17_00", "n03001627_17_01", "n03001627_17_02"]
    for i, R in enumerate(Rs):
        np.testing.assert_allclose(recs[f"n03001627_17_{i:02d}"]["R"], R, atol=1e-9)
        assert recs[f"n03001627_17_{i:02d}"]["category"] == "chair" and "t" not in recs[f"n03001627_17_{i:02d}"]
    assert conv.skipped["bad status or no distance"] == 2 and conv.unmapped == {"zebra_crossing_sign": 1}
    assert "no orientation rule for zebra_crossing_sign (1)" in conv.summary()
    assert len(imagenet3d.read_imagenet3d(tmp_path, split="val").records) == 3
    with pytest.raises(InputError, match="no split list"):
        imagenet3d.read_imagenet3d(tmp_path, split="train")
    mapped = imagenet3d.read_imagenet3d(tmp_path, category_map={"zebra_crossing_sign": "street sign"})
    assert any(r["category"] == "street sign" for r in mapped.records)


def test_pascal3d_mat_annotations_round_trip(tmp_path):
    import scipy.io

    R = random_rotations(1, 3)[0]
    az, el, th = (np.degrees(v) for v in imagenet3d.viewpoint_from_cam_from_obj(R))
    dt = [("class", "O"), ("viewpoint", "O"), ("bbox", "O"), ("truncated", "O")]
    objects = np.zeros((1, 3), dtype=dt)
    objects[0, 0] = (
        "car",
        {
            "azimuth": az,
            "elevation": el,
            "theta": th,
            "distance": 6.5,
            "focal": 1.0,
            "px": 250.0,
            "py": 180.0,
            "viewport": 3000.0,
            "azimuth_coarse": 0.0,
        },
        [1, 2, 3, 4],
        0,
    )
    objects[0, 1] = ("car", {"azimuth_coarse": 90.0, "elevation_coarse": 0.0, "distance": 0.0}, [1, 2, 3, 4], 0)
    objects[0, 2] = ("person", np.zeros((0, 0)), [1, 2, 3, 4], 0)
    folder = tmp_path / "Annotations" / "car_pascal"
    folder.mkdir(parents=True)
    scipy.io.savemat(folder / "2008_000027.mat", {"record": {"filename": "2008_000027.jpg", "objects": objects}})
    conv = imagenet3d.read_pascal3d(tmp_path)
    assert [r["image_id"] for r in conv.records] == ["2008_000027_00"]
    np.testing.assert_allclose(conv.records[0]["R"], R, atol=1e-9)
    assert conv.records[0]["category"] == "car automobile"  # the rules' spelling
    assert conv.skipped == {"no fine viewpoint": 1, "object of another class": 1}


# ---- HANDAL (BOP) ---------------------------------------------------------------------------------------
def write_bop_scene(root: Path, R_m2c, t_m2c_mm, info: dict, K) -> None:
    (root / "models").mkdir(parents=True, exist_ok=True)
    (root / "models" / "models_info.json").write_text(json.dumps({"3": info}))
    scene = root / "test" / "000301"
    scene.mkdir(parents=True, exist_ok=True)
    (scene / "scene_gt.json").write_text(
        json.dumps(
            {"0": [{"cam_R_m2c": np.asarray(R_m2c).reshape(-1).tolist(), "cam_t_m2c": list(t_m2c_mm), "obj_id": 3}]}
        )
    )
    (scene / "scene_camera.json").write_text(
        json.dumps({"0": {"cam_K": np.asarray(K).reshape(-1).tolist(), "depth_scale": 1.0}})
    )


def test_bop_ground_truth_gives_the_model_box_in_every9d_axes(tmp_path):
    R_m2c = random_rotations(1, 11)[0]
    t_m2c = np.array([12.0, -30.0, 480.0])
    info = {
        "diameter": 220.0,
        "min_x": -40.0,
        "min_y": -100.0,
        "min_z": -12.0,
        "size_x": 90.0,
        "size_y": 210.0,
        "size_z": 30.0,
    }
    A = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])  # LEFT = model +y, BACK = -x, TOP = +z
    root = tmp_path / "handal_dataset_spatulas"
    write_bop_scene(root, R_m2c, t_m2c, info, np.diag([600.0, 600.0, 1.0]))
    conv = bop.read_bop(root, "test", axes={"spatulas": A.tolist()})
    (rec,) = conv.records
    assert rec["image_id"] == "handal_dataset_spatulas/test/000301/000000" and rec["category"] == "spatula"
    R, t, e = (np.array(rec[k]) for k in ("R", "t", "extent"))
    np.testing.assert_allclose(e, [0.210, 0.090, 0.030], atol=1e-12)
    # BOP's own definition: model box corners through X_cam = R_m2c X + t (mm), as a set of 8 points
    lo, size = np.array([-40.0, -100.0, -12.0]), np.array([90.0, 210.0, 30.0])
    signs = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float)
    ref = ((lo + signs * size) @ R_m2c.T + t_m2c) / 1000.0
    ours = box_corners(R, t, e)
    d = np.linalg.norm(ours[:, None] - ref[None], axis=-1)
    assert d.min(axis=1).max() < 1e-12 and len(set(d.argmin(axis=1))) == 8
    np.testing.assert_allclose(R[:, 0], R_m2c @ A[0], atol=1e-12)  # LEFT column = the model's +y in the camera
    assert "t" in rec and np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(bop.read_cameras(root / "test" / "000301")[0], np.diag([600.0, 600.0, 1.0]))
    with pytest.raises(InputError, match="signed permutation"):
        bop.read_bop(root, "test", axes={"spatulas": rotation_about([0, 0, 1], 0.3).tolist()})
    with pytest.raises(InputError, match="give the category"):
        bop.read_bop(tmp_path, "test")


# ---- Objectron ------------------------------------------------------------------------------------------
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, wire: int, payload: bytes) -> bytes:
    return _varint(number << 3 | wire) + payload


def _msg(number: int, body: bytes) -> bytes:
    return _field(number, 2, _varint(len(body)) + body)


def _f32(number: int, x: float) -> bytes:
    return _field(number, 5, struct.pack("<f", x))


def _i32(number: int, x: int) -> bytes:
    return _field(number, 0, _varint(x))


def _str(number: int, s: str) -> bytes:
    return _msg(number, s.encode())


def objectron_keypoints(R_cv, t_cv, extent, portrait: bool):
    """The 9 keypoints of Objectron's definition (centre, corners (x, y, z) = (-,-,-), (-,-,+), ... with
    x = LEFT, y = TOP, z = front = -BACK) in the ARKit camera (x right, y up, z towards the viewer)."""
    signs = [(-1, -1, -1), (-1, -1, 1), (-1, 1, -1), (-1, 1, 1), (1, -1, -1), (1, -1, 1), (1, 1, -1), (1, 1, 1)]
    local = [np.zeros(3)] + [np.array([sx * extent[0], -sz * extent[1], sy * extent[2]]) / 2 for sx, sy, sz in signs]
    cv = np.array([R_cv @ p + t_cv for p in local])
    # portrait frames: OpenCV x = ARKit +y, y = ARKit +x, z = -ARKit z; landscape: (x, -y, -z)
    gl = np.stack([cv[:, 1], cv[:, 0], -cv[:, 2]], 1) if portrait else cv * [1, -1, -1]
    uv = cv[:, :2] / cv[:, 2:] * 500.0 + [240.0, 320.0]
    return gl, uv / [480.0, 640.0]


def write_pbdata(path: Path, frames: list[tuple[int, np.ndarray, np.ndarray]], category: str, visibility=1.0):
    """A Sequence in protobuf wire format, written by hand from Objectron's .proto field numbers."""
    obj = _i32(1, 0) + _str(2, category) + _i32(3, 1)
    body = _msg(1, obj)
    for fid, kp3, kp2 in frames:
        kps = b"".join(
            _msg(
                2,
                _i32(1, i)
                + _msg(2, _f32(1, p[0]) + _f32(2, p[1]) + _f32(3, p[2]))
                + _msg(3, _f32(1, q[0]) + _f32(2, q[1]) + _f32(3, 1.0)),
            )
            for i, (p, q) in enumerate(zip(kp3, kp2))
        )
        ann = _i32(1, 0) + kps + _f32(3, visibility)
        cam = _field(3, 2, _varint(64) + struct.pack("<16f", *np.eye(4).reshape(-1)))  # packed transform
        body += _msg(2, _i32(1, fid) + _msg(2, ann) + _msg(3, cam) + _field(4, 1, struct.pack("<d", 0.5 * fid)))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(body)


def test_objectron_keypoints_give_the_pose_exactly():
    R = random_rotations(1, 5)[0]
    t, e = np.array([0.1, -0.05, 1.3]), np.array([0.3, 0.2, 0.5])
    for portrait in (True, False):
        gl, _ = objectron_keypoints(R, t, e, portrait)
        R2, t2, e2 = objectron.pose_from_keypoints(gl, "portrait" if portrait else "landscape")
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(t2, t, atol=1e-12)
        np.testing.assert_allclose(e2, e, atol=1e-12)
    with pytest.raises(InputError, match="right-handed"):
        objectron.box_from_keypoints(gl * [1, 1, -1])  # a mirrored box


@pytest.mark.parametrize("portrait", [True, False])
def test_objectron_pbdata_round_trip(tmp_path, portrait):
    Rs = random_rotations(2, 9)
    frames, truth = [], []
    for fid, R in enumerate(Rs):
        t, e = np.array([0.05 * fid, 0.02, 1.1 + 0.1 * fid]), np.array([0.4, 0.35, 0.8])
        kp3, kp2 = objectron_keypoints(R, t, e, portrait)
        frames.append((fid * 10, kp3, kp2))
        truth.append((R, t, e))
    path = tmp_path / "annotations" / "chair" / "batch-2" / "7.pbdata"
    write_pbdata(path, frames, "chair")
    conv = objectron.read_objectron(tmp_path / "annotations")
    assert [r["image_id"] for r in conv.records] == ["chair/batch-2/7/0", "chair/batch-2/7/10"]
    for rec, (R, t, e) in zip(conv.records, truth):
        assert rec["category"] == "chair"
        np.testing.assert_allclose(rec["R"], R, atol=2e-6)  # keypoints are float32 in the protobuf
        np.testing.assert_allclose(rec["t"], t, atol=2e-6)
        np.testing.assert_allclose(rec["extent"], e, atol=2e-6)
    other = objectron.read_objectron(path, orientation="landscape" if portrait else "portrait").records[0]
    assert degrees_between(np.array(other["R"])[:, 2], truth[0][0][:, 2]) > 1  # the wrong camera differs
    write_pbdata(tmp_path / "hidden.pbdata", frames[:1], "chair", visibility=0.05)
    assert objectron.read_objectron(tmp_path / "hidden.pbdata").skipped["not visible or behind the camera"] == 1
    (tmp_path / "junk.pbdata").write_bytes(b"\xff\xff\xff")
    with pytest.raises(InputError, match="not an Objectron annotation"):
        objectron.read_objectron(tmp_path / "junk.pbdata")


# ---- Orient Anything --------------------------------------------------------------------------------------
def test_orient_anything_angles_mean_what_they_say():
    front = orient_anything.cam_from_obj(0.0, 0.0, 0.0)
    np.testing.assert_allclose(front, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)  # front faces the camera
    above = orient_anything.cam_from_obj(0.0, 30.0, 0.0)  # camera 30 degrees above: the top tilts towards it
    np.testing.assert_allclose(above[:, 2], [0, -np.cos(np.radians(30)), -np.sin(np.radians(30))], atol=1e-12)
    left = orient_anything.cam_from_obj(90.0, 0.0, 0.0)  # azimuth 90: the camera is on the object's left
    np.testing.assert_allclose(left[:, 0], [0, 0, -1], atol=1e-12)
    rolled = orient_anything.cam_from_obj(0.0, 0.0, 20.0)  # in-plane rotation keeps the viewing direction
    np.testing.assert_allclose(rolled[2], front[2], atol=1e-12)
    assert degrees_between(rolled[:, 2], front[:, 2]) == pytest.approx(20.0)


def test_orient_anything_round_trip_and_files(tmp_path):
    Rs = random_rotations(50, 4)
    az, po, ro = orient_anything.angles_from_cam_from_obj(Rs)
    assert az.min() >= 0 and az.max() < 360 and np.abs(po).max() <= 90
    np.testing.assert_allclose(orient_anything.cam_from_obj(az, po, ro), Rs, atol=1e-9)
    rows = [
        {
            "image_id": f"img{i}",
            "category": "mug",
            "azimuth": float(a),
            "polar": float(p),
            "rotation": float(r),
            "confidence": 0.9,
        }
        for i, (a, p, r) in enumerate(zip(az[:3], po[:3], ro[:3]))
    ]
    (tmp_path / "oa.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    conv = orient_anything.read_predictions(tmp_path / "oa.jsonl")
    np.testing.assert_allclose([r["R"] for r in conv.records], Rs[:3], atol=1e-9)
    lines = ["image_id,azimuth,elevation,rotation"] + [
        f"{r['image_id']},{r['azimuth']!r},{r['polar']!r},{r['rotation']!r}" for r in rows
    ]
    (tmp_path / "oa.csv").write_text("\n".join(lines) + "\n")
    csv_conv = orient_anything.read_predictions(tmp_path / "oa.csv", category="mug")
    np.testing.assert_allclose([r["R"] for r in csv_conv.records], Rs[:3], atol=1e-9)
    with pytest.raises(InputError, match="category"):
        orient_anything.read_predictions(tmp_path / "oa.csv")


# ---- the CLI -------------------------------------------------------------------------------------------
def test_convert_cli_output_is_read_by_every9d_eval(tmp_path, capsys):
    from every9d.cli.app import main

    root = tmp_path / "handal_dataset_mugs"
    write_bop_scene(
        root,
        random_rotations(1, 2)[0],
        [0.0, 0.0, 400.0],
        {"min_x": -40.0, "min_y": -50.0, "min_z": -45.0, "size_x": 80.0, "size_y": 120.0, "size_z": 90.0},
        np.eye(3),
    )

    def run(*args):
        try:
            main([str(a) for a in args])
        except SystemExit as exc:
            return int(exc.code or 0)
        return 0

    assert run("convert", "handal", root, "--out", tmp_path / "gt.jsonl") == 0
    assert "1 records" in capsys.readouterr().out
    assert (
        run("eval", "--gt", tmp_path / "gt.jsonl", "--pred", tmp_path / "gt.jsonl", "--out", tmp_path / "r.json") == 0
    )
    overall = json.loads((tmp_path / "r.json").read_text())["overall"]
    assert overall["acc30_sym"] == 1.0 and overall["iou3d_sym"] == pytest.approx(1.0)
    assert run("convert", "handal", tmp_path / "nowhere", "--out", tmp_path / "x.jsonl", "--category", "mugs") == 2
    assert "models_info.json: not found" in capsys.readouterr().err
