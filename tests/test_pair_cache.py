"""The pipeline's cache of pair alignments: a cached pair is the pair recomputed, every step reads it."""

import json

import numpy as np
import pytest

from every9d.alignment import AlignConfig, align, align_many
from every9d.alignment.align import Alignment
from every9d.alignment.consistency import check_cluster
from every9d.alignment.multi import MultiConfig, align_to_references
from every9d.alignment.synthetic_surfaces import make_instance
from every9d.errors import InputError
from every9d.pipeline.artifacts import PairAlignment
from every9d.pipeline.tasks import PairCache, pair_artifact

pytest.importorskip("torch")
pytest.importorskip("trimesh")

FAST = dict(n_hypotheses=200, refine_steps=15, rescore_top=8, top_k=2, field_resolution=24)


def _fields(a: Alignment) -> dict:
    """Every field but the timings, NaN made comparable."""
    d = a.to_dict()
    d.pop("timings")
    return {k: ("nan" if isinstance(v, float) and np.isnan(v) else v) for k, v in d.items()}


@pytest.fixture()
def surfaces(tmp_path):
    """Four chairs' surfaces, each saved in its own video folder: id -> (surface, file)."""
    out = {}
    for i in range(4):
        inst = make_instance("chair", 10 + i, video_id=f"chair_{i}", n_vertices=300)
        folder = tmp_path / inst.surface.video_id
        folder.mkdir()
        path = folder / "surface-x.npz"
        inst.surface.save(path)
        out[inst.surface.video_id] = (inst.surface, str(path))
    return out


def test_an_alignment_survives_its_file_exactly(surfaces, tmp_path):
    (a_s, _), (b_s, _) = surfaces["chair_0"], surfaces["chair_1"]
    ok = align(a_s, b_s, AlignConfig(**FAST))
    assert ok.ok and ok.ref_from_src is not None
    PairAlignment(ok).save(tmp_path / "ok.json")
    back = PairAlignment.load(tmp_path / "ok.json").alignment
    assert _fields(back) == _fields(ok) and back.timings == ok.timings
    assert np.array_equal(back.ref_from_src.R, ok.ref_from_src.R) and back.ref_from_src.src == "world:chair_0"
    failed = Alignment(ok=False, reason="too few vertices", src_id="a", ref_id="b")
    PairAlignment(failed).save(tmp_path / "failed.json")
    again = PairAlignment.load(tmp_path / "failed.json").alignment
    assert not again.ok and again.ref_from_src is None and np.isnan(again.total) and again.reason == failed.reason
    (tmp_path / "bad.json").write_text(json.dumps({"schema": PairAlignment.SCHEMA, "version": 1, "alignment": {}}))
    with pytest.raises(InputError, match="bad.json: malformed pair alignment"):
        PairAlignment.load(tmp_path / "bad.json")


def test_the_cache_computes_each_pair_once_and_returns_what_align_many_returns(surfaces):
    cfg = AlignConfig(**FAST)
    files = {v: p for v, (_, p) in surfaces.items()}
    s = {v: surf for v, (surf, _) in surfaces.items()}
    direct = align_many([s["chair_1"], s["chair_2"]], s["chair_0"], cfg)
    cache = PairCache(files, cfg)
    first = cache([s["chair_1"], s["chair_2"]], s["chair_0"], cfg)
    assert (cache.computed, cache.hits) == (2, 0)
    assert [_fields(a) for a in first] == [_fields(a) for a in direct]
    # the file is in the source's folder, named by the config and both surfaces
    path = cache.path("chair_1", "chair_0")
    assert path is not None and path.is_file() and path.parent.name == "chair_1"
    assert path.name == pair_artifact(cfg, files["chair_1"], "chair_0", files["chair_0"])
    assert cache.path("chair_0", "chair_1") != path  # a pair is ordered
    # a fresh cache (another worker) reads both back and computes only the new pair
    other = PairCache(files, cfg)
    again = other([s["chair_2"], s["chair_3"], s["chair_1"]], s["chair_0"])
    assert (other.computed, other.hits) == (1, 2)
    assert _fields(again[0]) == _fields(first[1]) and _fields(again[2]) == _fields(first[0])
    assert _fields(again[1]) == _fields(align(s["chair_3"], s["chair_0"], cfg))
    # another config is not this cache's: computed, not read
    slow = AlignConfig(**{**FAST, "n_hypotheses": 150})
    assert other([s["chair_1"]], s["chair_0"], slow)[0].n_hypotheses != 0 and other.hits == 2


def test_an_unreadable_pair_is_recomputed_and_an_unnamed_surface_aligned_uncached(surfaces, tmp_path):
    cfg = AlignConfig(**FAST)
    s = {v: surf for v, (surf, _) in surfaces.items()}
    files = {v: p for v, (_, p) in surfaces.items() if v != "chair_3"}
    cache = PairCache(files, cfg)
    want = cache([s["chair_1"]], s["chair_0"])[0]
    path = cache.path("chair_1", "chair_0")
    path.write_text("{not json")
    fresh = PairCache(files, cfg)
    assert _fields(fresh([s["chair_1"]], s["chair_0"])[0]) == _fields(want) and fresh.computed == 1
    assert PairAlignment.load(path).alignment.ok  # rewritten
    before = sorted(p.name for p in tmp_path.rglob("pair-*.json"))
    unnamed = fresh([s["chair_3"]], s["chair_0"])[0]
    assert unnamed.ok and fresh.path("chair_3", "chair_0") is None
    assert sorted(p.name for p in tmp_path.rglob("pair-*.json")) == before


def test_multi_reference_alignment_and_cycle_checks_read_the_cached_pairs(surfaces):
    """The steps the align stage runs give the same results through the cache, and the second reads
    the pairs the first computed (a member aligned to a reference that is another member)."""
    cfg = AlignConfig(**FAST)
    s = {v: surf for v, (surf, _) in surfaces.items()}
    files = {v: p for v, (_, p) in surfaces.items()}
    mc = MultiConfig(n_references=2)
    plain = align_to_references(s["chair_1"], [s["chair_0"], s["chair_2"]], cfg, mc)
    cache = PairCache(files, cfg)
    cached = align_to_references(s["chair_1"], [s["chair_0"], s["chair_2"]], cfg, mc, align_fn=cache)
    assert cached.reference_id == plain.reference_id
    assert [_fields(a) for a in cached.candidates] == [_fields(a) for a in plain.candidates]
    assert cache.computed == 2
    members = {v: s[v] for v in ("chair_1", "chair_2", "chair_3")}
    to_ref = {v: align(members[v], s["chair_0"], cfg) for v in members}
    ref_from = {v: a.ref_from_src for v, a in to_ref.items()}
    conf = {v: float(a.confidence) for v, a in to_ref.items()}
    want = check_cluster("chair_0", members, ref_from, conf, align_config=cfg)
    got = check_cluster("chair_0", members, ref_from, conf, align_config=cfg, align_fn=cache)
    assert got.members == want.members
    assert [(c.a, c.b, c.ok, c.consistent) for c in got.checks] == [(c.a, c.b, c.ok, c.consistent) for c in want.checks]
    reused = sum(1 for c in want.checks if (c.a, c.b) == ("chair_1", "chair_2"))
    assert reused == 1  # the check chair_1 -> chair_2 is the multi-reference candidate above
    assert (cache.computed, cache.hits) == (2 + len(want.checks) - reused, reused)


def test_the_cache_can_be_turned_off_in_the_config(surfaces, tmp_path):
    from dataclasses import replace

    from every9d.cache import key_form

    cfg = AlignConfig(**FAST)
    s = {v: surf for v, (surf, _) in surfaces.items()}
    files = {v: p for v, (_, p) in surfaces.items()}
    off = PairCache(files, replace(cfg, pair_cache=False))
    a = off([s["chair_1"]], s["chair_0"])[0]
    assert a.ok and off.computed == 1 and not list(tmp_path.rglob("pair-*.json"))
    assert key_form(replace(cfg, pair_cache=False)) == key_form(cfg)  # a switch of the cache, not of results


def test_a_misspelt_switch_is_one_line_naming_the_field(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "every9d.cli.app",
            "init",
            str(tmp_path / "ws"),
            "--data",
            str(tmp_path),
            "--format",
            "synth",
            "--set",
            "alignment.pair_cache=maybe",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "error: --set alignment.pair_cache: AlignConfig.pair_cache expects bool, got 'maybe'"
    ]
