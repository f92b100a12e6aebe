"""`every9d stats DIR --out FIG`: real PNGs of the expected sizes with non-trivial content, a report that
embeds them, and viewpoint directions that agree with the cameras."""

from __future__ import annotations

import json

import export_fixtures as fx
import numpy as np
import pytest
from PIL import Image

from every9d.data.loaders import load_sequence
from every9d.export import stats
from every9d.export.categories import TOP_GROUPS, super_category
from every9d.export.dataset import export_dataset


@pytest.fixture(scope="module")
def world_and_export(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    ids = fx.make_world(root)
    out = tmp_path_factory.mktemp("exports") / "DIR"
    inp = fx.gt_input(root)
    inp.verification = {0: {"accept": 7, "skip": 2, "filter": 3}, 1: {"accept": 5, "filter": 1}}
    inp.references_per_video = {v: 1 + (k % 3 == 0) for k, v in enumerate(ids)}
    export_dataset(inp, out, fx.OPTIONS)
    return root, ids, out


def test_stats_cli_writes_real_figures_and_a_report(world_and_export, tmp_path, capsys):
    from every9d.cli.app import main

    _, _, out = world_and_export
    fig = tmp_path / "fig"
    with pytest.raises(SystemExit) as e:
        main(["stats", str(out), "--out", str(fig)])
    assert e.value.code == 0
    names = ["viewpoints", "viewpoints_per_category", "categories", "super_categories", "verification", "references"]
    report = (fig / "report.md").read_text()
    for name in names:
        path = fig / f"{name}.png"
        with Image.open(path) as im:
            assert im.format == "PNG"
            assert im.size == stats.figure_size(name, len(fx.CATS)), name
            a = np.asarray(im.convert("RGB")).astype(float)
        assert a.std() > 10 and len(np.unique(a.reshape(-1, 3), axis=0)) > 50, name  # not blank
        assert f"![{name}.png]({name}.png)" in report
    assert "| 0 | 7 | 3 | 2 | 58.3% |" in report  # accept, filter, skip, rate of iteration 0
    assert "| 2 | 4 |" in report  # 4 of the 12 videos needed 2 references
    assert "standing objects" in report and "containers and supports" in report
    assert "wrote" in capsys.readouterr().out


def test_viewpoint_directions_match_the_camera_centres(world_and_export):
    """Directions from frames.parquet (-R^T t) equal camera centres mapped into the object frame with the
    generator's own cameras and object pose (an independent route)."""
    root, ids, out = world_and_export
    data = stats.stats_from_export(out)
    expected = stats.ViewHistogram()
    for vid in ids:
        seq = load_sequence(root, "synth", vid)
        obj_from_world = seq.gt.world_from_obj.inverse()
        c = np.stack([obj_from_world.apply(cam.center) for cam in seq.cameras])
        expected.add(c / np.linalg.norm(c, axis=1, keepdims=True))
    assert data.views.total == len(ids) * fx.FRAMES
    np.testing.assert_array_equal(data.views.counts, expected.counts)
    lon, lat = stats.lon_lat(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]))
    np.testing.assert_allclose(lon[:2], [0, np.pi / 2])  # front, left
    assert lat[2] == pytest.approx(np.pi / 2)
    # synthetic orbits look from 10-60 degrees above the object: nothing below the equator
    assert data.views.counts[: data.views.n_lat // 2].sum() == 0
    assert set(data.per_category_views) == set(fx.CATS)
    assert sum(h.total for h in data.per_category_views.values()) == data.views.total


def test_density_is_per_steradian_relative_to_uniform():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200_000, 3))
    h = stats.ViewHistogram()
    h.add(d / np.linalg.norm(d, axis=1, keepdims=True))
    dens = h.coarsened(4).density()  # 20 degree bins: even the polar ones hold ~300 directions
    assert dens.mean() == pytest.approx(1.0, abs=0.05) and dens.min() > 0.7 and dens.max() < 1.3
    assert h.coarsened(4).counts.sum() == h.total


def test_super_categories_follow_the_rules_top_direction():
    assert super_category("chair") == "standing objects"
    assert super_category("car automobile") == "vehicles and animals"
    assert super_category("bottle") == "containers and supports"
    assert super_category("ball") == "no defined top"
    assert super_category("not a category") == "unknown"
    from every9d.orientation.rules import all_rules

    tops = {r.top.name for r in all_rules()}
    assert tops <= set(TOP_GROUPS)  # every rule's TOP has a named group


def test_stats_errors_name_the_file(world_and_export, tmp_path):
    import shutil

    from every9d.errors import InputError

    _, _, out = world_and_export
    copy = tmp_path / "DIR"
    shutil.copytree(out, copy)
    (copy / "stats.json").write_text(json.dumps({"categories": 3}))
    with pytest.raises(InputError, match="stats.json: malformed"):
        stats.stats_from_export(copy)
    (copy / "frames.parquet").write_bytes(b"not parquet")
    with pytest.raises(InputError, match="frames.parquet"):
        stats.stats_from_export(copy)
