"""Neural parts of reconstruction with tiny randomly initialised models of the real classes:
text-prompted masks (Grounding DINO + SAM), monocular depth (Depth Anything) and its robust
alignment, and the learned-SfM slots' messages."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
tr = pytest.importorskip("transformers")

from tiny_models import save_tiny_grounding_dino, save_tiny_sam  # noqa: E402

from every9d.data.sequence import CallableSource, Sequence  # noqa: E402
from every9d.errors import MissingDependencyError  # noqa: E402
from every9d.reconstruction import ReconstructionConfig, TextMaskConfig, get_backend  # noqa: E402
from every9d.reconstruction.masks import TextSegmenter, box_from_mask, get_masks  # noqa: E402
from every9d.reconstruction.mono_depth import MonoDepth, align_depth, fit_scale_shift  # noqa: E402


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    """Tiny Grounding DINO / SAM / Depth Anything saved to disk, as a user's local weights would be."""
    root = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    save_tiny_grounding_dino(root / "gd", n_extra_words=54)
    save_tiny_sam(root / "sam")

    da_cfg = tr.DepthAnythingConfig(
        backbone_config=tr.Dinov2Config(
            image_size=28,
            patch_size=14,
            hidden_size=16,
            num_hidden_layers=2,
            num_attention_heads=2,
            intermediate_size=16,
            out_features=["stage1", "stage2"],
            reshape_hidden_states=False,
        ),
        reassemble_hidden_size=16,
        reassemble_factors=[4, 2],
        neck_hidden_sizes=[8, 16],
        fusion_hidden_size=8,
        head_hidden_size=8,
        depth_estimation_type="relative",
    )
    tr.DepthAnythingForDepthEstimation(da_cfg).save_pretrained(root / "da")
    tr.DPTImageProcessor(
        size={"height": 28, "width": 28}, keep_aspect_ratio=True, ensure_multiple_of=14
    ).save_pretrained(root / "da")
    return root


def image(seed=0, h=60, w=80):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def test_segmenter_loads_from_local_folders_and_runs_end_to_end(tiny_models):
    seg = TextSegmenter.from_pretrained(
        TextMaskConfig(
            detector=str(tiny_models / "gd"),
            segmenter=str(tiny_models / "sam"),
            video_segmenter=None,
            box_threshold=0.0,
            text_threshold=0.0,
        )
    )
    boxes, scores = seg.detect(image(), "box")
    assert boxes.shape[1] == 4 and len(boxes) == len(scores) >= 1
    assert np.all(np.diff(scores) <= 0)  # best first
    assert np.all(boxes[:, [0, 2]] >= -1) and np.all(boxes[:, [0, 2]] <= 81)  # pixels of the 80 x 60 image
    masks = seg.segment(image(), boxes[:2])
    assert masks.shape == (min(2, len(boxes)), 60, 80) and masks.dtype == np.float32
    assert np.all((masks >= 0) & (masks <= 1))


def test_models_are_loaded_once_per_process(tiny_models):
    """Segmenting two videos loads Grounding DINO and SAM once: the process' model cache serves the second."""
    from every9d.cache import clear_models, loaded_models

    clear_models()
    cfg = TextMaskConfig(detector=str(tiny_models / "gd"), segmenter=str(tiny_models / "sam"), video_segmenter=None)
    a = TextSegmenter.from_pretrained(cfg)
    n = len(loaded_models())
    b = TextSegmenter.from_pretrained(cfg)
    assert n >= 3 and len(loaded_models()) == n  # detector, its processor, SAM, its processor: no new loads
    assert a.detector is b.detector and a.segmenter is b.segmenter
    MonoDepth.from_pretrained(str(tiny_models / "da"))
    MonoDepth.from_pretrained(str(tiny_models / "da"))
    assert len(loaded_models()) == n + 2  # Depth Anything and its processor, once
    from every9d.features.backends import get_extractor

    assert get_extractor("rgb", image_size=32) is get_extractor("rgb", image_size=32)
    assert get_extractor("rgb", image_size=32) is not get_extractor("rgb", image_size=48)


def test_box_prompt_reaches_sam_in_its_resized_frame(tiny_models, monkeypatch):
    seg = TextSegmenter.from_pretrained(
        TextMaskConfig(detector=str(tiny_models / "gd"), segmenter=str(tiny_models / "sam"), video_segmenter=None)
    )
    seen = {}
    forward = seg.segmenter.forward

    def spy(*args, **kwargs):
        seen["boxes"] = kwargs["input_boxes"].detach().cpu().numpy()
        return forward(*args, **kwargs)

    monkeypatch.setattr(seg.segmenter, "forward", spy)
    box = np.array([[10.0, 5.0, 40.0, 30.0]])
    masks = seg.segment(image(), box)
    # SAM sees the image resized so its longest side (80 px) becomes 64: coordinates scale by 0.8
    np.testing.assert_allclose(seen["boxes"].reshape(-1, 4), box * 0.8, atol=1e-6)
    assert masks.shape == (1, 60, 80)


def test_tracking_prompts_each_frame_with_the_previous_mask_box(tiny_models, monkeypatch):
    seg = TextSegmenter.from_pretrained(
        TextMaskConfig(detector=str(tiny_models / "gd"), segmenter=str(tiny_models / "sam"), video_segmenter=None)
    )
    prompts = []

    def fake_detect(img, prompt):
        return np.array([[20.0, 20.0, 30.0, 30.0]]), np.array([0.9])

    def fake_segment(img, boxes):  # the object moves 3 px right per frame: mask = box shifted
        prompts.append(boxes[0].copy())
        m = np.zeros(img.shape[:2], np.float32)
        x0, y0, x1, y1 = boxes[0].astype(int)
        m[y0:y1, x0 + 3 : x1 + 3] = 1.0
        return m[None]

    monkeypatch.setattr(seg, "detect", fake_detect)
    monkeypatch.setattr(seg, "segment", fake_segment)
    out = seg.segment_video([image(i) for i in range(4)], "box")
    assert [p[0] for p in prompts] == [20.0, 23.0, 26.0, 29.0]
    assert box_from_mask(out[3]).tolist() == [32.0, 20.0, 42.0, 30.0]


def test_text_masks_through_reconstruct_config(tiny_models):
    seq = Sequence("t/x", "box", np.arange(2), CallableSource(2, lambda i: image(i)))
    cfg = ReconstructionConfig(
        mask_source="text",
        text_masks=TextMaskConfig(
            detector=str(tiny_models / "gd"),
            segmenter=str(tiny_models / "sam"),
            video_segmenter=None,
            box_threshold=0.0,
            text_threshold=0.0,
        ),
    )
    masks = get_masks(seq, cfg)
    assert len(masks) == 2 and all(m.shape == (60, 80) for m in masks)


def test_missing_weights_are_one_clear_sentence(tmp_path):
    with pytest.raises(MissingDependencyError, match="not available locally"):
        TextSegmenter.from_pretrained(TextMaskConfig(detector=str(tmp_path / "nope")))
    with pytest.raises(MissingDependencyError, match="Depth Anything: weights .* not available locally"):
        MonoDepth.from_pretrained(str(tmp_path / "nope"))


def test_depth_anything_tiny_predicts_at_image_resolution(tiny_models):
    md = MonoDepth.from_pretrained(str(tiny_models / "da"))
    assert md.kind == "disparity"  # a relative model
    out = md.predict(image(h=50, w=70))
    assert out.shape == (50, 70) and np.all(np.isfinite(out))


def test_scale_shift_fit_with_outliers():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, 400)
    y = 3.0 * x + 0.5 + rng.normal(scale=0.005, size=400)
    y[:120] = rng.uniform(-5, 5, 120)  # 30% outliers
    s, b, inl = fit_scale_shift(x, y)
    assert s == pytest.approx(3.0, abs=0.02) and b == pytest.approx(0.5, abs=0.01)
    assert inl[120:].mean() > 0.98 and inl[:120].mean() < 0.2
    s_ls, _ = np.polyfit(x, y, 1)
    assert abs(s_ls - 3.0) > 0.1  # plain least squares is pulled away


def test_align_depth_in_inverse_depth_recovers_metric_depth():
    rng = np.random.default_rng(1)
    H, W = 40, 50
    z = 1.0 + np.add.outer(np.linspace(0, 1, H), np.linspace(0, 2, W))  # true depth 1..4
    pred = 7.0 / z - 0.8  # a disparity-like output: affine in 1/z
    uv = np.c_[rng.uniform(0, W, 200), rng.uniform(0, H, 200)]
    zs = z[uv[:, 1].astype(int), uv[:, 0].astype(int)].copy()
    zs[:40] *= rng.uniform(1.5, 3, 40)  # occluded / wrong anchors
    depth = align_depth(pred, uv, zs, kind="disparity")
    np.testing.assert_allclose(depth, z, rtol=0.01)
    wrong = align_depth(pred, uv, zs, kind="depth")  # fitting in depth space cannot represent 1/z
    assert np.abs(wrong - z).max() > 0.1


@pytest.mark.parametrize("name,package", [("vggt", "vggt"), ("vggsfm", "vggsfm")])
def test_learned_backends_say_what_is_missing(name, package):
    import importlib.util

    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed")
    seq = Sequence("t/x", "box", np.arange(2), CallableSource(2, lambda i: image(i)))
    with pytest.raises(MissingDependencyError, match=f"backend '{name}' needs the '{package}' package"):
        get_backend(name)(seq, [np.ones((60, 80))] * 2, ReconstructionConfig(backend=name))
