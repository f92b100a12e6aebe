"""benchmarks/real_meshes.py: a textured mesh becomes a CO3Dv2 set whose ground truth composes with the
loader's cameras, in the canonical frame the catalogue's axes name."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import real_meshes  # noqa: E402

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("embreex")


def test_axes_are_a_signed_permutation_and_never_a_reflection():
    R = real_meshes.axes_rotation(["x", "-z", "y"])  # a mesh with +y up: TOP is its y
    np.testing.assert_allclose(R @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(R @ [0.0, 0.0, 1.0], [0.0, -1.0, 0.0])
    assert np.isclose(np.linalg.det(R), 1.0)
    with pytest.raises(ValueError, match="reflection"):
        real_meshes.axes_rotation(["x", "z", "y"])
    with pytest.raises(ValueError, match="permutation"):
        real_meshes.axes_rotation(["x", "x", "y"])


def _package(root: Path) -> Path:
    """A fake unpacked package holding a box OBJ with UVs and a two-colour texture, +y up."""
    from PIL import Image

    pkg = root / "pkg"
    (pkg / "obj").mkdir(parents=True)
    box = trimesh.creation.box(extents=(0.2, 0.6, 0.15))  # tallest along y: the mesh's up
    uv = np.c_[np.zeros(len(box.vertices)), (box.vertices[:, 1] > 0).astype(float) * 0.9 + 0.05]
    img = np.zeros((8, 8, 3), np.uint8)
    img[:4] = (40, 40, 220)  # v > 0.5 (top rows of the image): blue, the up end
    img[4:] = (220, 40, 40)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(img))
    box.export(pkg / "obj" / "box.obj")
    Image.fromarray(img).save(pkg / "obj" / "tex.png")
    return pkg


def test_make_writes_a_co3d_set_with_truth_outside_it(tmp_path):
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.simulation import load_truth_file

    _package(tmp_path / "meshes")
    cat = {
        "packages": {"pkg": "0"},
        "kept_out": [],
        "meshes": [
            {
                "category": "can",
                "package": "pkg",
                "path": "obj/box.obj",
                "texture": "obj/tex.png",
                "axes": ["x", "-z", "y"],
            }
        ],
    }
    (tmp_path / "cat.json").write_text(json.dumps(cat))
    out = tmp_path / "set"
    real_meshes.main(
        [
            "make",
            str(out),
            "--meshes",
            str(tmp_path / "meshes"),
            "--catalogue",
            str(tmp_path / "cat.json"),
            "--videos",
            "3",
            "--frames",
            "4",
            "--size",
            "48",
            "--lying",
            "0.5",
            "--texture-samples",
            "4000",
            "--perturb",
            "jpeg",
        ]
    )
    seqs = json.loads((out / "gt" / "sequences.json").read_text())
    assert sorted(seqs) == ["can/synth_000", "can/synth_001", "can/synth_002"]
    truth = load_truth_file(out / "gt" / "sequences.json")
    frames = {d["image_id"]: d for d in map(json.loads, (out / "gt" / "frames.jsonl").read_text().splitlines())}
    for vid, meta in seqs.items():
        R = truth[vid].world_from_obj.R
        assert meta["upright"] == bool(R[2, 2] >= np.cos(np.radians(45)))  # TOP (the mesh's y) up or not
        ext = np.asarray(meta["extent"])
        assert int(np.argmax(ext)) == 2  # the mesh's long y is TOP, whatever the stretch, taper and bend
        seq = load_sequence(out / "co3d", "co3d", vid)
        for i in range(len(seq)):
            cam = seq.cameras[i]
            rec = frames[f"{vid}/{int(seq.frame_numbers[i])}"]
            np.testing.assert_allclose(cam.R @ R, np.asarray(rec["R"]), atol=1e-6)  # cam_from_obj
    assert not (out / "source_world").exists()


def test_the_shipped_catalogue_names_rules_packages_and_rotations():
    """Every mesh of benchmarks/real_meshes.json: a category with an orientation rule, a package `fetch` downloads,
    axes that are a rotation; the kept-out categories are catalogued ones, and the wheels the unseen sets' meshes
    come from are not used."""
    from every9d.orientation.rules import rule_for

    cat = real_meshes.load_catalogue()
    cats = {m["category"] for m in cat["meshes"]}
    assert set(cat["kept_out"]) < cats
    for m in cat["meshes"]:
        rule_for(m["category"])  # raises for a category without a rule
        assert m["package"] in cat["packages"] and m["path"].endswith(".obj") and m["texture"]
        assert np.isclose(np.linalg.det(real_meshes.axes_rotation(m["axes"])), 1.0)
    assert not {"pybullet", "pybullet_data", "robosuite"} & set(cat["packages"])
