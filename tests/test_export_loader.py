"""The shard loader: every sample exactly once per epoch over DDP ranks x DataLoader workers, equal batch
counts per rank, fresh shard and within-shard orders every epoch; the pure plan behind it."""

from __future__ import annotations

from collections import Counter

import export_fixtures as fx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.errors import InputError
from every9d.export import sampling
from every9d.export.dataset import export_dataset


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    fx.make_world(root)
    out = tmp_path_factory.mktemp("exports") / "DIR"
    # 6 train videos x 8 frames = 48 samples in shards of 7: 7 shards, the last one of 6
    report = export_dataset(fx.gt_input(root, reconstruction_world=False), out, fx.OPTIONS)
    assert report.n_train_samples == 48
    return out


def _keys(out, split="train"):
    from every9d.export.loader import ShardDataset

    return [s["key"] for s in ShardDataset(out, split, shuffle=False)]


def test_every_sample_once_per_epoch_over_2_workers_x_2_ranks(exported):
    from torch.utils.data import DataLoader

    from every9d.export.loader import ShardDataset

    everything = _keys(exported)
    assert len(everything) == len(set(everything)) == 48
    orders = []
    for epoch in (0, 1):
        keys, batches = [], {}
        for rank in (0, 1):
            ds = ShardDataset(exported, "train", seed=5, batch_size=5, image_size=16, rank=rank, world_size=2)
            ds.set_epoch(epoch)
            got = list(DataLoader(ds, batch_size=None, num_workers=2))
            batches[rank] = [len(b["key"]) for b in got]
            assert len(got) == len(ds) == 5  # ceil(48 / (2 * 5))
            assert all(b["rgb"].shape[1:] == (3, 16, 16) for b in got)
            keys += [k for b in got for k in b["key"]]
        assert Counter(keys) == Counter(everything), f"epoch {epoch}: a sample repeated or dropped"
        assert len(batches[0]) == len(batches[1]) and max(max(v) for v in batches.values()) <= 5
        orders.append(keys)
    assert orders[0] != orders[1]  # shuffled again


def test_sample_mode_and_shard_counts_not_divisible_by_ranks(exported):
    """7 shards over 3 ranks x 2 workers, no batching: ranks get 16 samples each, all distinct."""
    from torch.utils.data import DataLoader

    from every9d.export.loader import ShardDataset

    keys = []
    for rank in range(3):
        ds = ShardDataset(exported, "train", rank=rank, world_size=3)
        got = [s["key"] for s in DataLoader(ds, batch_size=None, num_workers=2)]
        assert len(got) == len(ds) == 16
        keys += got
    assert Counter(keys) == Counter(_keys(exported))


def test_shuffling_between_and_within_shards(exported):
    from every9d.export.loader import ShardDataset

    ds = ShardDataset(exported, "train", seed=1)
    shard_of = {}
    for i, (path, n) in enumerate(ds.shards):
        for k, s in enumerate(_raw_keys(path)):
            shard_of[s] = (i, k)
    e0 = [s["key"] for s in ds]
    ds.set_epoch(1)
    e1 = [s["key"] for s in ds]
    assert sorted(e0) == sorted(e1) == sorted(shard_of)
    first_shards = [shard_of[k][0] for k in e0[::7]]
    assert first_shards != sorted(first_shards)  # shard order shuffled
    run = [shard_of[k][1] for k in e0 if shard_of[k][0] == shard_of[e0[0]][0]]
    assert run != sorted(run)  # within-shard order shuffled
    assert e0 != e1
    ds2 = ShardDataset(exported, "train", seed=1)
    assert [s["key"] for s in ds2] == e0  # seeded: reproducible


def _raw_keys(path):
    from every9d.export.shards import iter_raw_samples

    return [s["__key__"] for s in iter_raw_samples(path)]


def test_loader_errors(exported, tmp_path):
    import shutil

    from every9d.export.loader import ShardDataset

    with pytest.raises(InputError, match="index not found"):
        ShardDataset(tmp_path, "train")
    with pytest.raises(InputError, match="no split 'val'"):
        ShardDataset(exported, "val")
    with pytest.raises(InputError, match="cannot give 5 ranks"):
        ShardDataset(exported, "test", batch_size=1, rank=0, world_size=5)  # 24 samples: 5 batches of 1 each? no
    copy = tmp_path / "DIR"
    shutil.copytree(exported, copy)
    path = copy / "shards" / "train-000000.tar"
    path.write_bytes(path.read_bytes()[:3000])
    ds = ShardDataset(copy, "train", shuffle=False)
    with pytest.raises(InputError, match="train-000000.tar"):
        list(ds)


# --- the plan ----------------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    counts=st.lists(st.integers(0, 9), min_size=1, max_size=9),
    world=st.integers(1, 4),
    workers=st.integers(1, 3),
    batch=st.one_of(st.none(), st.integers(1, 6)),
    epoch=st.integers(0, 3),
    shuffle=st.booleans(),
)
def test_plan_covers_every_sample_exactly_once(counts, world, workers, batch, epoch, shuffle):
    n = sum(counts)
    if n == 0:
        return
    try:
        plans = {
            (r, w): sampling.plan(counts, 7, epoch, r, world, w, workers, batch, shuffle)
            for r in range(world)
            for w in range(workers)
        }
    except InputError as exc:
        assert batch is not None and "cannot give" in str(exc)
        assert n // world < sampling.batches_per_rank(n, world, batch)
        return
    seen = Counter()
    for p in plans.values():
        got = 0
        for run in p.runs:
            order = sampling.within_shard_order(counts[run.shard], 7, epoch, run.shard, shuffle)
            seen.update((run.shard, int(i)) for i in order[run.lo : run.hi])
            got += run.hi - run.lo
        assert got == p.n_samples
        if batch is not None:
            assert sum(p.batches) == p.n_samples and all(1 <= b <= batch for b in p.batches)
    assert seen == Counter((s, i) for s, c in enumerate(counts) for i in range(c))
    per_rank = [sum(plans[r, w].n_samples for w in range(workers)) for r in range(world)]
    assert max(per_rank) - min(per_rank) <= 1
    if batch is not None:
        n_batches = {sum(len(plans[r, w].batches) for w in range(workers)) for r in range(world)}
        assert n_batches == {sampling.batches_per_rank(n, world, batch)}


def test_batch_sizes_fill_exactly():
    assert sampling.batch_sizes(10, 3, 4) == [4, 4, 2]
    assert sampling.batch_sizes(4, 2, 4) == [3, 1]
    assert sampling.batch_sizes(8, 2, 4) == [4, 4]
    with pytest.raises(InputError):
        sampling.batch_sizes(1, 2, 4)


def test_a_rank_never_gets_an_empty_batch_count_mismatch():
    """9 samples, 2 ranks, batch 4: rank sizes 5 and 4 must both give 2 batches (not 2 and 1)."""
    plans = [sampling.plan([9], 0, 0, r, 2, batch_size=4) for r in (0, 1)]
    assert [p.batches for p in plans] == [(4, 1), (3, 1)]


def test_shard_sink_writes_tars_that_tarfile_and_webdataset_read_back(tmp_path):
    """Members in sorted order, mtime 0, ustar headers (pax only for a name too long for ustar), the same
    bytes for the same samples, and every sample read back whole by the shard reader."""
    import tarfile

    from every9d.export.shards import ShardSink, iter_raw_samples

    long_id = "c/" + "v" * 240  # too long for ustar's 100 + 155 characters
    samples = [
        {"__key__": f"mug/{i:06d}", "rgb.jpg": bytes([i]) * (300 + i), "pose.json": '{"i": %d}' % i, "mask.png": b"m"}
        for i in range(5)
    ] + [{"__key__": f"{long_id}/000001", "rgb.jpg": b"x" * 513, "pose.json": "{}", "mask.png": b""}]
    paths = []
    for run in ("a", "b"):
        (tmp_path / run).mkdir()
        sink = ShardSink(tmp_path / run, "train", shard_size=4)
        names = [sink.write(s) for s in samples]
        assert names == ["train-000000.tar"] * 4 + ["train-000001.tar"] * 2
        assert sink.close() == [("train-000000.tar", 4), ("train-000001.tar", 2)]
        paths.append(sorted((tmp_path / run).iterdir()))
    for pa, pb in zip(*paths):
        assert pa.read_bytes() == pb.read_bytes()  # deterministic
        assert pa.stat().st_size % tarfile.RECORDSIZE == 0
    with tarfile.open(paths[0][0]) as tar:
        members = tar.getmembers()
        assert [m.name for m in members[:3]] == ["mug/000000.mask.png", "mug/000000.pose.json", "mug/000000.rgb.jpg"]
        assert all(m.mtime == 0 and m.mode == 0o444 for m in members)
        assert not any(m.pax_headers for m in members)
        assert tar.extractfile(members[2]).read() == bytes([0]) * 300
    with tarfile.open(paths[0][1]) as tar:
        assert tar.getmembers()[-1].name == f"{long_id}/000001.rgb.jpg"
    back = [r for p in paths[0] for r in iter_raw_samples(p)]
    assert [r["__key__"] for r in back] == [s["__key__"] for s in samples]
    for r, s in zip(back, samples):
        assert (
            r["rgb.jpg"] == s["rgb.jpg"]
            and r["pose.json"] == s["pose.json"].encode()
            and r["mask.png"] == s["mask.png"]
        )


@pytest.mark.parametrize(
    "name,size", [("mug/000001.rgb.jpg", 0), ("a" * 100, 513), ("x" * 60 + "/" + "y" * 60 + ".png", 7)]
)
def test_tar_headers_are_the_ones_tarfile_writes(name, size):
    """The export's own ustar header packing against the standard library's, byte for byte."""
    import tarfile

    from every9d.export.shards import _tar_header

    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, 0, 0o444
    info.uname = info.gname = "every9d"
    assert _tar_header(name, size) == info.tobuf(tarfile.USTAR_FORMAT, "utf-8", "surrogateescape")
