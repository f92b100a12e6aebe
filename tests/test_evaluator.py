"""The evaluator: hand-computed metrics, the `every9d eval` / `every9d rules` CLIs, and bad input."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from every9d.errors import InputError
from every9d.evaluation import evaluate, load_records
from every9d.orientation.symmetry import axis_rotation

EVERY9D = [sys.executable, "-m", "every9d.cli.app"]


def deg(a):
    return np.radians(a)


def rec(image_id, category, R, t=None, extent=None):
    out = {"image_id": image_id, "category": category, "R": np.asarray(R).tolist()}
    if t is not None:
        out["t"], out["extent"] = list(map(float, t)), list(map(float, extent))
    return out


I3 = np.eye(3)
Rz90 = axis_rotation(2, deg(90))
Rx90 = axis_rotation(0, deg(90))

# Hand-computed case (see EXPECTED):
#  bottle, Cinf(top): b1 a quarter turn about TOP of a 1x2x3 box (err 90 / sym 0; IoU 1/3 / sym 1),
#                     b2 tilted 20 deg about LEFT, rotation only (IoU missing), b3 no prediction.
#  mug, identity:     m1 exact rotation, box shifted by half its 2-unit side (IoU 4/12), m2 40 deg about TOP, rotation only.
#  ball, SO3:         k1 a 1x1x2 box turned 90 deg about LEFT (err 90 / sym 0; IoU 1/3 / sym 1).
GT = [
    rec("b1", "bottle", I3, [0, 0, 5], [1, 2, 3]),
    rec("b2", "bottle", I3, [0, 0, 5], [1, 1, 2]),
    rec("b3", "Bottle", I3, [0, 0, 5], [1, 1, 2]),
    rec("m1", "mug", I3, [0, 0, 4], [2, 2, 2]),
    rec("m2", "mug", I3, [0, 0, 4], [2, 2, 2]),
    rec("k1", "ball", I3, [0, 0, 3], [1, 1, 2]),
]
PRED = [
    rec("k1", "ball", Rx90, [0, 0, 3], [1, 1, 2]),
    rec("b1", "bottle", Rz90, [0, 0, 5], [1, 2, 3]),
    rec("b2", "bottle", axis_rotation(0, deg(20))),
    rec("m1", "mug", I3, [1, 0, 4], [2, 2, 2]),
    rec("m2", "mug", axis_rotation(2, deg(40))),
    rec("zzz", "mug", I3),  # not in GT: reported and ignored
]
EXPECTED_CAT = {
    "bottle": dict(
        acc30=1 / 3,
        acc30_sym=2 / 3,
        acc15=0,
        acc15_sym=1 / 3,
        iou3d=1 / 6,
        iou3d_sym=1 / 2,
        median_err_deg=90,
        median_err_sym_deg=20,
        n_images=3,
        n_missing=1,
        group="Cinf(top)",
    ),
    "mug": dict(
        acc30=1 / 2,
        acc30_sym=1 / 2,
        acc15=1 / 2,
        acc15_sym=1 / 2,
        iou3d=1 / 3,
        iou3d_sym=1 / 3,
        median_err_deg=20,
        median_err_sym_deg=20,
        n_images=2,
        n_missing=0,
        group="identity",
    ),
    "ball": dict(
        acc30=0,
        acc30_sym=1,
        acc15=0,
        acc15_sym=1,
        iou3d=1 / 3,
        iou3d_sym=1,
        median_err_deg=90,
        median_err_sym_deg=0,
        n_images=1,
        n_missing=0,
        group="SO3",
    ),
}
EXPECTED_OVERALL = dict(
    acc30=5 / 18,
    acc30_sym=13 / 18,
    acc15=1 / 6,
    acc15_sym=11 / 18,
    iou3d=5 / 18,
    iou3d_sym=11 / 18,
    median_err_deg=200 / 3,
    median_err_sym_deg=40 / 3,
    n_images=6,
    n_missing=1,
)


def check_report(d):
    for cat, exp in EXPECTED_CAT.items():
        for k, v in exp.items():
            got = d["per_category"][cat][k]
            assert got == (
                pytest.approx(v, abs=1e-6)
                if isinstance(v, float) or isinstance(v, int) and not k.startswith("n_")
                else v
            ), (cat, k, got, v)
    for k, v in EXPECTED_OVERALL.items():
        assert d["overall"][k] == pytest.approx(v, abs=1e-6), (k, d["overall"][k], v)
    assert set(d["per_category"]) == set(EXPECTED_CAT)


def write_jsonl(path, records):
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    return path


def run_cli(*args):
    return subprocess.run(EVERY9D + list(args), capture_output=True, text=True, timeout=120)


# --- Python API ---------------------------------------------------------------------------------------
def test_evaluate_hand_computed():
    report = evaluate(GT, PRED, thresholds=[15])
    d = report.to_dict()
    check_report(d)
    assert d["ignored_predictions"] == {"count": 1, "image_ids": ["zzz"]}
    assert report.per_category["bottle"]["n_iou"] == 2  # b1 and the missing b3 (0); b2 is rotation only
    table = report.table()
    assert "Cinf(top)" in table and "acc15" in table and "27.8" in table  # 5/18 = 27.8 %


def test_load_records_roundtrip(tmp_path):
    p = write_jsonl(tmp_path / "gt.jsonl", GT)
    recs = load_records(p)
    assert [r.image_id for r in recs] == ["b1", "b2", "b3", "m1", "m2", "k1"]
    assert recs[2].category == "bottle" and recs[0].has_box and recs[0].where == f"{p}:1"
    assert np.allclose(recs[0].extent, [1, 2, 3])


def test_prediction_without_any_match_is_failure():
    report = evaluate([rec("a", "mug", I3)], [])
    o = report.overall
    assert o["acc30"] == 0 and o["median_err_deg"] == pytest.approx(180) and o["n_missing"] == 1
    assert o["iou3d"] == 0.0  # a missing prediction has IoU 0 even for rotation-only ground truth


def test_rotation_only_iou_is_missing():
    report = evaluate([rec("a", "mug", I3, [0, 0, 1], [1, 1, 1])], [rec("a", "mug", I3)])
    assert report.overall["iou3d"] is None and report.overall["acc30"] == 1.0


def test_symmetry_only_helps():
    from every9d.geometry.rotations import random_rotations

    cats = ["bottle", "spatula", "towel", "chopping board", "mug", "ball"]
    Rg, Rp = random_rotations(60, 1), random_rotations(60, 2)
    gt = [rec(str(i), cats[i % 6], Rg[i]) for i in range(60)]
    pred = [rec(str(i), cats[i % 6], Rp[i]) for i in range(60)]
    rep = evaluate(gt, pred, thresholds=[45, 90])
    for c, m in rep.per_category.items():
        for k in ("acc30", "acc45", "acc90"):
            assert m[k + "_sym"] >= m[k]
        assert m["median_err_sym_deg"] <= m["median_err_deg"] + 1e-9
    assert rep.per_category["mug"]["acc90_sym"] == rep.per_category["mug"]["acc90"]
    assert rep.per_category["ball"]["acc30_sym"] == 1.0
    assert rep.per_category["bottle"]["median_err_sym_deg"] < rep.per_category["bottle"]["median_err_deg"]


def test_bad_thresholds():
    with pytest.raises(InputError, match="threshold"):
        evaluate([rec("a", "mug", I3)], [], thresholds=[0])


# --- CLI ----------------------------------------------------------------------------------------------
def test_cli_eval_rotation_only_end_to_end(tmp_path):
    gt = write_jsonl(
        tmp_path / "gt.jsonl",
        [rec("a", "bottle", I3), rec("b", "bottle", I3), rec("c", "spatula", I3), rec("d", "spatula", I3)],
    )
    pred = write_jsonl(
        tmp_path / "pred.jsonl",
        [
            rec("a", "bottle", axis_rotation(2, deg(170))),  # free spin: 170 / 0
            rec("b", "bottle", axis_rotation(0, deg(25))),  # tilt: 25 / 25
            rec("c", "spatula", axis_rotation(2, deg(160))),  # C2(top): 160 / 20
            rec("d", "spatula", axis_rotation(0, deg(50))),  # 50 / 50
            rec("e", "spatula", I3),
        ],
    )
    out = tmp_path / "sub" / "report.json"
    p = run_cli(
        "eval", "--gt", str(gt), "--pred", str(pred), "--out", str(out), "--thresholds", "10,45", "--thresholds", "60"
    )
    assert p.returncode == 0, p.stderr
    spaced = tmp_path / "spaced.json"  # the documented form: several values after one --thresholds
    p2 = run_cli("eval", "--gt", str(gt), "--pred", str(pred), "--thresholds", "10", "45", "60", "--out", str(spaced))
    assert p2.returncode == 0, p2.stderr
    assert json.loads(spaced.read_text())["per_category"] == json.loads(out.read_text())["per_category"]
    d = json.loads(out.read_text())
    b, s = d["per_category"]["bottle"], d["per_category"]["spatula"]
    assert (b["acc30"], b["acc30_sym"], s["acc30"], s["acc30_sym"]) == (0.5, 1.0, 0.0, 0.5)
    assert (b["acc10_sym"], b["acc45"], b["acc45_sym"], s["acc60"], s["acc60_sym"]) == (0.5, 0.5, 1.0, 0.5, 1.0)
    assert b["median_err_deg"] == pytest.approx(97.5) and b["median_err_sym_deg"] == pytest.approx(12.5)
    assert s["median_err_deg"] == pytest.approx(105) and s["median_err_sym_deg"] == pytest.approx(35)
    assert d["overall"]["acc30"] == 0.25 and d["overall"]["acc30_sym"] == 0.75
    assert d["overall"]["median_err_sym_deg"] == pytest.approx(23.75)
    assert d["overall"]["iou3d"] is None and d["overall"]["n_images"] == 4 and d["overall"]["n_missing"] == 0
    assert d["ignored_predictions"]["count"] == 1
    assert "Acc@30 25.0  Acc@30 sym 75.0" in p.stdout and "spatula" in p.stdout and "C2(top)" in p.stdout
    assert "1 predictions for image ids not in" in p.stderr and "(e)" in p.stderr


def test_cli_eval_boxes_end_to_end(tmp_path):
    gt = write_jsonl(tmp_path / "gt.jsonl", GT)
    pred = write_jsonl(tmp_path / "pred.jsonl", PRED)
    out = tmp_path / "report.json"
    p = run_cli("eval", "--gt", str(gt), "--pred", str(pred), "--out", str(out), "--thresholds", "15")
    assert p.returncode == 0, p.stderr
    check_report(json.loads(out.read_text()))


GOOD = json.dumps(rec("a", "mug", I3, [0, 0, 1], [1, 1, 1]))


@pytest.mark.parametrize(
    "bad_line, message",
    [
        ('{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,1]]', "invalid JSON"),
        ('{"image_id": "x", "category": "mug"}', "missing key 'R'"),
        ('{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0]]}', "shape"),
        (
            '{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0], "extent": [1,1,1]}',
            "t: expected",
        ),
        ('{"image_id": "x", "category": "mug", "R": [[NaN,0,0],[0,1,0],[0,0,1]]}', "NaN"),
        (
            '{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,NaN], "extent": [1,1,1]}',
            "NaN",
        ),
        ('{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,-1]]}', "not a rotation"),
        ('{"image_id": "x", "category": "mug", "R": [[2,0,0],[0,1,0],[0,0,1]]}', "not a rotation"),
        (
            '{"image_id": "a", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,1]]}',
            "duplicate image_id 'a' \\(first on line 1\\)",
        ),
        (
            '{"image_id": "x", "category": "mugg", "R": [[1,0,0],[0,1,0],[0,0,1]]}',
            "unknown category 'mugg'.*closest: mug",
        ),
        ('{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,1]}', "'extent' is missing"),
        (
            '{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,1], "extent": [1,0,1]}',
            "> 0",
        ),
        ("[1, 2, 3]", "expected a JSON object"),
        ('{"image_id": "x", "category": "mug", "R": "identity"}', "R"),
    ],
    ids=[
        "json",
        "missing",
        "shape",
        "t-shape",
        "nan",
        "nan-t",
        "reflection",
        "scaled",
        "duplicate",
        "category",
        "half-box",
        "zero-extent",
        "not-object",
        "R-string",
    ],
)
def test_malformed_input_names_file_and_line(tmp_path, bad_line, message):
    import re

    good = write_jsonl(tmp_path / "good.jsonl", [json.loads(GOOD)])
    bad = tmp_path / "bad.jsonl"
    bad.write_text(GOOD + "\n\n" + bad_line + "\n")  # line 2 blank, the bad record on line 3
    with pytest.raises(InputError, match=re.escape(f"{bad}:3: ") + ".*" + message):
        load_records(bad)
    for args in (["--gt", str(good), "--pred", str(bad)], ["--gt", str(bad), "--pred", str(good)]):
        if message.startswith("invalid JSON") or message.startswith("duplicate"):  # CLI path: two cases suffice
            p = run_cli("eval", *args)
            assert p.returncode == 2, (p.stdout, p.stderr)
            assert f"{bad}:3:" in p.stderr and p.stderr.startswith("error:") and p.stderr.count("\n") == 1


@pytest.mark.parametrize("which", ["shape", "nan", "reflection", "category", "missing"])
def test_malformed_cli_exit_code(tmp_path, which):
    lines = {
        "shape": '{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0]]}',
        "nan": '{"image_id": "x", "category": "mug", "R": [[NaN,0,0],[0,1,0],[0,0,1]]}',
        "reflection": '{"image_id": "x", "category": "mug", "R": [[1,0,0],[0,1,0],[0,0,-1]]}',
        "category": '{"image_id": "x", "category": "mugg", "R": [[1,0,0],[0,1,0],[0,0,1]]}',
        "missing": '{"image_id": "x", "category": "mug"}',
    }
    good = write_jsonl(tmp_path / "good.jsonl", [json.loads(GOOD)])
    bad = tmp_path / "pred.jsonl"
    bad.write_text(GOOD + "\n" + lines[which] + "\n")
    p = run_cli("eval", "--gt", str(good), "--pred", str(bad))
    assert p.returncode == 2 and f"{bad}:2:" in p.stderr, p.stderr


def test_project_rotations(tmp_path):
    R = I3 + 1e-3 * np.array([[0, 1, 0], [0, 0, 0], [0, 0, 0]])  # off by 1e-3: not a rotation within 1e-4
    good = write_jsonl(tmp_path / "gt.jsonl", [rec("a", "mug", I3)])
    bad = write_jsonl(tmp_path / "pred.jsonl", [rec("a", "mug", R)])
    p = run_cli("eval", "--gt", str(good), "--pred", str(bad))
    assert p.returncode == 2 and f"{bad}:1:" in p.stderr and "not a rotation" in p.stderr
    out = tmp_path / "r.json"
    p = run_cli("eval", "--gt", str(good), "--pred", str(bad), "--project-rotations", "--out", str(out))
    assert p.returncode == 0, p.stderr
    d = json.loads(out.read_text())
    assert d["n_projected_rotations"] == 1 and "re-orthonormalised 1" in p.stdout
    assert d["overall"]["median_err_deg"] == pytest.approx(math.degrees(5e-4), abs=1e-3)  # half the skew


def test_cli_missing_file_and_bad_threshold(tmp_path):
    good = write_jsonl(tmp_path / "gt.jsonl", [rec("a", "mug", I3)])
    p = run_cli("eval", "--gt", str(tmp_path / "nope.jsonl"), "--pred", str(good))
    assert p.returncode == 2 and "nope.jsonl: cannot read" in p.stderr
    p = run_cli("eval", "--gt", str(good), "--pred", str(good), "--thresholds", "abc")
    assert p.returncode == 2 and "--thresholds" in p.stderr


# --- rules CLI ----------------------------------------------------------------------------------------
def test_cli_rules_category():
    p = run_cli("rules", "Chopping_Board")
    assert p.returncode == 0, p.stderr
    assert "LEFT along grab two hands left right, BACK -, TOP contain or support upward and downward" in p.stdout
    assert "axis" in p.stdout and "Axis of hands grabbing left and right, e.g. tray." in p.stdout
    assert "symmetry group: D2" in p.stdout
    p = run_cli("rules", "bottel")
    assert p.returncode == 2 and "closest: bottle" in p.stderr


def test_cli_rules_list():
    p = run_cli("rules", "--list")
    assert p.returncode == 0, p.stderr
    rows = [line.split("\t") for line in p.stdout.splitlines()]
    assert len(rows) == 1069 and all(len(r) == 5 for r in rows)
    table = {r[0]: r[1:] for r in rows}
    assert table["mug"] == ["-", "along stand grab one hand grab away from function", "stand upward", "identity"]
    assert table["bottle"] == ["-", "-", "contain or support upward", "Cinf(top)"]
    assert table["ball"] == ["-", "-", "-", "SO3"]
    assert table["towel"] == ["-", "toward and away from user", "-", "Cinf+flip(back)"]


def test_cli_help():
    for cmd in (["rules", "--help"], ["eval", "--help"]):
        p = run_cli(*cmd)
        assert p.returncode == 0 and "Usage" in p.stdout


def test_category_mismatch_uses_ground_truth_category():
    # GT says bottle (Cinf(top)); the prediction calls it a mug (identity): the bottle's symmetry applies.
    rep = evaluate([rec("a", "bottle", I3)], [rec("a", "mug", axis_rotation(2, deg(120)))])
    assert list(rep.per_category) == ["bottle"]
    assert rep.overall["acc30_sym"] == 1.0 and rep.overall["acc30"] == 0.0
    assert rep.to_dict()["category_mismatches"] == {"count": 1, "image_ids": ["a"]}
    assert "1 predictions name another category" in rep.table()


def test_multi_value_options_are_expanded_before_parsing():
    from every9d.cli.app import expand_multi_value_options as expand

    assert expand(["eval", "--thresholds", "10", "45", "--out", "r.json"]) == [
        "eval",
        "--thresholds",
        "10",
        "--thresholds",
        "45",
        "--out",
        "r.json",
    ]
    assert expand(["eval", "--thresholds", "10,45", "--gt", "g"]) == ["eval", "--thresholds", "10,45", "--gt", "g"]
    assert expand(["rules", "mug"]) == ["rules", "mug"]
    assert expand(["eval", "--thresholds", "abc", "x"]) == ["eval", "--thresholds", "abc", "x"]
