"""The monocular 9D pose model: its math against independent references, training, checkpoints, prediction."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # the test machine's 2 cores are shared: one thread is faster than two contended ones

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_samples as ss  # noqa: E402

from every9d.errors import InputError  # noqa: E402
from every9d.geometry.rotations import random_rotations, rotation_about  # noqa: E402
from every9d.model import fusion, points  # noqa: E402
from every9d.model.config import LossConfig, ModelConfig, TrainConfig, tiny_model_config  # noqa: E402
from every9d.model.losses import pose_loss, rotation_angles  # noqa: E402
from every9d.model.network import PoseNet, count_parameters, format_parameters, rotation_from_6d  # noqa: E402
from every9d.orientation.symmetry import SymmetryGroup  # noqa: E402


@pytest.fixture(scope="module")
def world_samples(tmp_path_factory):
    root = ss.tiny_world(tmp_path_factory.mktemp("world") / "w")
    return ss.world_samples(root, max_size=64)


@pytest.fixture(scope="module")
def batches(world_samples):
    return ss.make_batches([s for s in world_samples if s["split"] == "train"], 8, 64, seed=0)


# ---- fusion: back-projection and point normalisation -------------------------------------------------
def test_backprojected_pixels_reproject_to_their_centres():
    K = torch.tensor([[[50.0, 0, 20.5], [0, 55.0, 18.0], [0, 0, 1]]])
    depth = torch.rand(1, 1, 40, 40) + 1.0
    index = torch.tensor([[0, 41, 799, 1599]])
    X = fusion.backproject(index, depth, K, torch.tensor([True]))[0]
    uv = (X @ K[0].T)[:, :2] / X[:, 2:]
    np.testing.assert_allclose(uv.numpy(), [[0.5, 0.5], [1.5, 1.5], [39.5, 19.5], [39.5, 39.5]], atol=1e-4)
    np.testing.assert_allclose(X[:, 2].numpy(), depth.reshape(-1)[index[0]].numpy(), rtol=1e-6)


def test_point_normalisation_round_trip_and_clamp():
    g = torch.Generator().manual_seed(0)
    P = torch.randn(3, 501, 3, generator=g, dtype=torch.float64) * torch.tensor([0.2, 0.5, 0.1], dtype=torch.float64)
    P = P + torch.tensor([0.3, -0.1, 2.0], dtype=torch.float64)
    P[:, 0] = torch.tensor([50.0, 0.0, 0.0], dtype=torch.float64)  # an outlier per cloud
    p, center, scale = fusion.normalize_points(P, clamp=3.0)
    np.testing.assert_allclose(center.numpy(), np.median(P.numpy(), axis=1), atol=1e-12)  # odd count: exact median
    q = np.quantile(P.numpy(), [0.25, 0.75], axis=1)
    np.testing.assert_allclose(scale.numpy(), (q[1] - q[0]).mean(-1), rtol=1e-12)
    assert float(p.norm(dim=-1).max()) <= 3.0 + 1e-9 and abs(float(p[0, 0].norm()) - 3.0) < 1e-9
    inside = (P - center[:, None]).norm(dim=-1) / scale[:, None] <= 3.0
    back, _ = fusion.denormalize(
        p.reshape(-1, 3),
        torch.ones(len(p.reshape(-1, 3)), 3, dtype=torch.float64),
        center.repeat_interleave(501, 0),
        scale.repeat_interleave(501),
    )
    np.testing.assert_allclose(back.reshape(P.shape)[inside].numpy(), P[inside].numpy(), atol=1e-12)
    _, e = fusion.denormalize(
        torch.zeros(3, 3, dtype=torch.float64), torch.ones(3, 3, dtype=torch.float64), center, scale
    )
    np.testing.assert_allclose(e.numpy(), scale[:, None].expand(3, 3).numpy())


def test_sampling_depends_on_the_sample_not_its_batch():
    mask = torch.zeros(3, 1, 16, 16)
    mask[:, :, 4:12, 4:12] = 1
    depth = torch.ones(3, 1, 16, 16)
    depth[1] = 0  # no depth: drawn from the mask, no geometry
    idx, geo = fusion.sample_pixels(mask, depth, torch.tensor([True, True, False]), ["a", "b", "c"], 64, seed=1, step=5)
    assert geo.tolist() == [True, False, False]
    u, v = idx % 16, idx // 16
    assert bool(((u >= 4) & (u < 12) & (v >= 4) & (v < 12)).all())
    alone, _ = fusion.sample_pixels(mask[2:], depth[2:], torch.tensor([False]), ["c"], 64, seed=1, step=5)
    assert torch.equal(alone[0], idx[2])
    other_step, _ = fusion.sample_pixels(mask[2:], depth[2:], torch.tensor([False]), ["c"], 64, seed=1, step=6)
    assert not torch.equal(other_step[0], idx[2])


# ---- the point backbone's parts against independent references ----------------------------------------
def test_submanifold_conv_equals_dense_conv3d_at_occupied_voxels():
    g = torch.Generator().manual_seed(0)
    occ = torch.rand(7, 6, 5, generator=g) < 0.35
    grid = torch.nonzero(occ)
    feat = torch.randn(len(grid), 4, generator=g, dtype=torch.float64)
    conv = points.SubmanifoldConv(4, 5).double()
    out = conv(points.Voxels(grid, torch.zeros(len(grid), dtype=torch.int64), feat))
    dense = torch.zeros(1, 4, 7, 6, 5, dtype=torch.float64)
    dense[0, :, grid[:, 0], grid[:, 1], grid[:, 2]] = feat.T
    # weight row k*C_in + c multiplies the neighbour at offset OFFSETS[k] = (dx, dy, dz)
    w = conv.weight.detach().view(27, 4, 5)
    wd = torch.zeros(5, 4, 3, 3, 3, dtype=torch.float64)
    for k, (dx, dy, dz) in enumerate(points._OFFSETS.tolist()):
        wd[:, :, dx + 1, dy + 1, dz + 1] = w[k].T
    ref = torch.nn.functional.conv3d(dense, wd, conv.bias.detach(), padding=1)[0]
    np.testing.assert_allclose(out.detach().numpy(), ref[:, grid[:, 0], grid[:, 1], grid[:, 2]].T.numpy(), atol=1e-12)


def test_point_rope_scores_depend_only_on_relative_position():
    g = torch.Generator().manual_seed(1)
    q, k = (
        torch.randn(2, 10, 12, generator=g, dtype=torch.float64),
        torch.randn(2, 10, 12, generator=g, dtype=torch.float64),
    )
    pos = torch.randint(0, 50, (10, 3), generator=g)
    shift = torch.tensor([7, -3, 11])
    s1 = points.point_rope(q, pos, 100.0) @ points.point_rope(k, pos, 100.0).transpose(-1, -2)
    s2 = points.point_rope(q, pos + shift, 100.0) @ points.point_rope(k, pos + shift, 100.0).transpose(-1, -2)
    np.testing.assert_allclose(s1.numpy(), s2.numpy(), atol=1e-10)
    assert not np.allclose(s1.numpy(), (q @ k.transpose(-1, -2)).numpy())  # the encoding does something
    np.testing.assert_allclose(points.point_rope(q, pos, 100.0).norm(dim=-1).numpy(), q.norm(dim=-1).numpy())


def test_attention_windows_cover_each_voxel_once_within_its_sample():
    g = torch.Generator().manual_seed(2)
    batch = torch.tensor([0] * 23 + [1] * 5 + [2] * 9)
    grid = torch.randint(0, 30, (len(batch), 3), generator=g)
    index, valid = points.attention_windows(points.Voxels(grid, batch, torch.zeros(len(batch), 1)), 8, (0, 1, 2))
    assert index.shape[1] == 8 and sorted(index[valid].tolist()) == list(range(len(batch)))
    for row, ok in zip(index, valid):
        assert len(set(batch[row[ok]].tolist())) == 1


def test_point_backbone_output_does_not_depend_on_the_rest_of_the_batch():
    cfg = tiny_model_config().points
    net = points.PointBackbone(5, cfg, clamp=4.0).eval()
    g = torch.Generator().manual_seed(3)
    xyz, f = torch.randn(3, 200, 3, generator=g), torch.randn(3, 200, 5, generator=g)
    with torch.no_grad():
        together = net(xyz, f)
        alone = net(xyz[1:2], f[1:2])
    assert together.shape == (3, 200, cfg.decoder_channels[0])
    np.testing.assert_allclose(together[1].numpy(), alone[0].numpy(), atol=1e-5)


# ---- rotation head and losses --------------------------------------------------------------------------
def test_rotation_from_6d_matches_the_geometry_module():
    from every9d.geometry.rotations import rotation_from_6d as ref

    d6 = torch.randn(20, 6, dtype=torch.float64)
    np.testing.assert_allclose(rotation_from_6d(d6).numpy(), ref(d6.numpy()), atol=1e-12)


@pytest.mark.parametrize("group", ["identity", "C2(top)", "D2", "Cinf(top)", "Cinf+flip(left)", "SO3"])
def test_symmetric_rotation_loss_is_the_evaluators_error(group):
    from every9d.orientation.symmetry import group_from_name

    g = group_from_name(group)
    R_gt, R_pr = random_rotations(64, 0), random_rotations(64, 1)
    ours = rotation_angles(torch.from_numpy(R_gt), torch.from_numpy(R_pr), [group] * 64).numpy()
    np.testing.assert_allclose(ours, g.error(R_gt, R_pr), atol=2e-3)  # acos clamp at 1 - 1e-6 only near 0
    plain = rotation_angles(torch.from_numpy(R_gt), torch.from_numpy(R_pr), None).numpy()
    np.testing.assert_allclose(plain, SymmetryGroup("identity").error(R_gt, R_pr), atol=2e-3)


@pytest.mark.parametrize(
    "group,S",
    [
        ("Cinf(top)", rotation_about([0, 0, 1], 1.1)),
        ("C2(top)", rotation_about([0, 0, 1], np.pi)),
        ("D2", rotation_about([1, 0, 0], np.pi)),
        ("Cinf+flip(left)", rotation_about([0, 1, 0], np.pi) @ rotation_about([1, 0, 0], 0.7)),
    ],
)
def test_symmetric_equivalent_has_zero_symmetric_loss_but_not_plain_loss(group, S):
    R_gt = torch.from_numpy(random_rotations(4, 3))
    R_eq = R_gt @ torch.from_numpy(S)
    R_eq.requires_grad_(True)
    batch = {
        "R": R_gt,
        "t": torch.zeros(4, 3, dtype=torch.float64),
        "extent": torch.ones(4, 3, dtype=torch.float64),
        "has_translation": torch.zeros(4, dtype=torch.bool),
        "symmetry": [group] * 4,
    }
    pred = {
        "R": R_eq,
        "t_n": torch.zeros(4, 3, dtype=torch.float64, requires_grad=True),
        "e_n": torch.ones(4, 3, dtype=torch.float64),
        "center": torch.zeros(4, 3, dtype=torch.float64),
        "scale": torch.ones(4, dtype=torch.float64),
        "geometry": torch.ones(4, dtype=torch.bool),
    }
    sym, terms = pose_loss(pred, batch, LossConfig(symmetry_aware=True))
    plain, _ = pose_loss(pred, batch, LossConfig(symmetry_aware=False))
    assert float(terms["rotation_deg"]) < 0.2
    assert float(plain.detach()) > 0.1 * 0.5  # w_rot * at least ~0.5 rad
    sym.backward()
    assert torch.isfinite(R_eq.grad).all()


def test_translation_and_size_losses_skip_orientation_only_samples():
    B = 4
    batch = {
        "R": torch.eye(3).repeat(B, 1, 1),
        "t": torch.tensor([[0.0, 0, 1]] * 2 + [[99.0, 99, 99]] * 2),
        "extent": torch.tensor([[1.0, 1, 1]] * 2 + [[50.0, 50, 50]] * 2),
        "has_translation": torch.tensor([True, True, False, False]),
        "symmetry": ["identity"] * B,
    }
    pred = {
        "R": torch.eye(3).repeat(B, 1, 1),
        "t_n": torch.zeros(B, 3),
        "e_n": torch.ones(B, 3),
        "center": torch.zeros(B, 3),
        "scale": torch.ones(B),
        "geometry": torch.ones(B, dtype=torch.bool),
    }
    _, terms = pose_loss(pred, batch, LossConfig())
    assert float(terms["translation"]) == pytest.approx(1 / 3) and float(terms["size"]) == pytest.approx(0.0)


# ---- parameters ------------------------------------------------------------------------------------
def test_parameter_counts():
    model = PoseNet(tiny_model_config())
    c = count_parameters(model)
    assert c["total"] == sum(p.numel() for p in model.parameters())
    assert c["frozen"] == sum(p.numel() for p in model.encoder.parameters()) > 4_000_000  # Lite0 is frozen
    assert c["trainable"] == sum(p.numel() for n, p in model.named_parameters() if not n.startswith("encoder."))
    conv = points.SubmanifoldConv(6, 10)
    assert count_parameters(torch.nn.Sequential(conv))["total"] == 27 * 6 * 10 + 10
    assert "trainable" in format_parameters(c) and f"{c['total'] / 1e6:.2f}M" in format_parameters(c)
    full = count_parameters(PoseNet(ModelConfig()))
    assert 10e6 < full["parts"]["points"]["trainable"] < 16e6  # LitePT-S-sized point backbone


# ---- training, checkpoints, prediction --------------------------------------------------------------
def fast_cfg(**loss) -> tuple[ModelConfig, TrainConfig]:
    return tiny_model_config(), TrainConfig(
        steps=2, batch_size=8, lr=2e-3, checkpoint_every=1000, progress=False, loss=LossConfig(**loss), device="cpu"
    )


def test_training_lowers_the_loss_and_a_checkpoint_reloads_to_identical_predictions(tmp_path, batches):
    from every9d.model.inference import predict
    from every9d.model.runs import load_model
    from every9d.model.training import train

    mcfg, tcfg = fast_cfg()
    tcfg.steps = 40
    res = train(batches[:2], tmp_path / "run", mcfg, tcfg)
    log = [json.loads(line) for line in (tmp_path / "run" / "losses.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, 41))
    first, last = np.mean([r["loss"] for r in log[:5]]), np.mean([r["loss"] for r in log[-5:]])
    assert last < 0.6 * first, (first, last)
    assert (tmp_path / "run" / "losses.png").stat().st_size > 10_000
    assert res.parameters["trainable"] < res.parameters["total"]
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["schema"] == "every9d.model.run" and cfg["train"]["steps"] == 40
    # the reloaded model predicts exactly what a second reload predicts, and what the trained weights do
    model = load_model(tmp_path / "run")
    again = load_model(tmp_path / "run")
    with torch.no_grad():
        a, b = model(batches[1]), again(batches[1])
    for k in ("R", "t", "extent"):
        assert torch.equal(a[k], b[k])
    p1, p2 = predict(model, batches[1:2]), predict(again, batches[1:2])
    assert p1 == p2 and len(p1) == len(batches[1]["key"])
    assert not np.allclose(p1[0]["R"], predict(PoseNet(mcfg), batches[1:2])[0]["R"])  # trained != untrained


def test_resumed_training_equals_uninterrupted_training(tmp_path, batches):
    from every9d.model.runs import read_checkpoint
    from every9d.model.training import train

    mcfg, tcfg = fast_cfg()
    tcfg.steps = 4
    train(batches[:3], tmp_path / "straight", mcfg, tcfg)
    tcfg.steps, tcfg.checkpoint_every = 2, 1
    train(batches[:3], tmp_path / "resumed", mcfg, tcfg)
    assert read_checkpoint(tmp_path / "resumed")["step"] == 2
    tcfg.steps = 4
    train(batches[:3], tmp_path / "resumed", None, tcfg)
    a, b = read_checkpoint(tmp_path / "straight"), read_checkpoint(tmp_path / "resumed")
    n = len(batches[:3])
    expected = (4, 3 // n, 4 - (3 // n) * n)  # epochs of n batches each, the 4th batch consumed
    assert (a["step"], a["epoch"], a["batch_in_epoch"]) == (b["step"], b["epoch"], b["batch_in_epoch"]) == expected
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    steps = [json.loads(x)["step"] for x in (tmp_path / "resumed" / "losses.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    with pytest.raises(InputError, match="another model config"):
        train(batches[:3], tmp_path / "resumed", ModelConfig(), tcfg)


def test_mixed_batches_train_the_second_dataset_on_orientation_only(tmp_path, batches):
    from every9d.model.training import concat_batches, train

    mixed = concat_batches(batches[0], batches[1], orientation_only_b=True)
    n0 = len(batches[0]["key"])
    assert mixed["has_translation"][:n0].all() and not mixed["has_translation"][n0:].any()
    assert mixed["key"] == batches[0]["key"] + batches[1]["key"]
    mcfg, tcfg = fast_cfg()
    res = train(batches[:1], tmp_path / "mixed", mcfg, tcfg, second_data=batches[1:2])
    assert res.step == 2


def test_predictions_are_evaluator_jsonl(tmp_path, world_samples, batches):
    from every9d.evaluation import evaluate, load_records
    from every9d.model.inference import predict, write_records

    test = [s for s in world_samples if s["split"] == "test"]
    recs = predict(PoseNet(tiny_model_config()), ss.make_batches(test, 8, 64))
    path = write_records(recs, tmp_path / "pred.jsonl")
    loaded = load_records(path)
    assert len(loaded) == len(test) and all(r.has_box for r in loaded)
    report = evaluate(ss.gt_records(test), loaded)
    assert report.overall["n_missing"] == 0 and report.overall["n_iou"] == len(test)


def test_a_crop_without_depth_gets_a_rotation_only_prediction(batches):
    from every9d.model.inference import predict

    b = dict(batches[0])
    b["has_depth"] = b["has_depth"].clone()
    b["has_depth"][0] = False
    recs = predict(PoseNet(tiny_model_config()), [b])
    assert "t" not in recs[0] and all("t" in r for r in recs[1:])


def test_bad_batch_says_what_is_expected(batches):
    b = dict(batches[0])
    del b["K"]
    with pytest.raises(InputError, match="missing \\['K'\\]"):
        PoseNet(tiny_model_config())(b)


def test_frozen_encoder_cache_reuses_a_keys_dense_map(batches):
    from every9d.model.encoders import ImageEncoder

    cfg = tiny_model_config().encoder
    plain = ImageEncoder(cfg)
    cfg.cache_size = 6
    cached = ImageEncoder(cfg, model=plain.net)
    b = batches[0]
    ref = plain(b["rgb"])
    torch.testing.assert_close(cached(b["rgb"], b["key"]), ref, atol=1e-5, rtol=1e-4)
    assert len(cached._cache) == 6  # bounded: the 8 maps of the batch, least recent dropped
    noise = torch.rand_like(b["rgb"])
    again = cached(noise, b["key"])  # known keys: the cached maps, not the new pixels
    torch.testing.assert_close(again[2:], ref[2:], atol=1e-5, rtol=1e-4)
    assert not torch.allclose(again[:2], ref[:2], atol=1e-3)  # the two dropped keys were encoded again


def test_dino_encoder_from_a_local_folder(tmp_path, batches):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    Dinov2Model(
        Dinov2Config(
            hidden_size=24,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=32,
            patch_size=8,
            image_size=32,
        )
    ).save_pretrained(tmp_path / "dino")
    cfg = tiny_model_config(backend="dinov2", path=str(tmp_path / "dino"), image_size=32)
    model = PoseNet(cfg)
    assert model.encoder.dim == 24 and model.encoder.stride == 8
    dense = model.encoder(batches[0]["rgb"])
    assert dense.shape == (8, 24, 4, 4)
    out = model(batches[0])
    assert torch.isfinite(out["R"]).all()
    with pytest.raises(InputError, match="does not exist"):
        PoseNet(tiny_model_config(backend="dinov2", path=str(tmp_path / "missing")))
