"""SAM2 video propagation of text-prompted masks with a tiny randomly initialised Sam2VideoModel saved
to disk and loaded through TextSegmenter.from_pretrained, checked against the transformers model API
driven directly (frame by frame, and on the time-reversed clip for the backward pass)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
tr = pytest.importorskip("transformers")
if not hasattr(tr, "Sam2VideoModel"):
    pytest.skip("transformers has no Sam2VideoModel", allow_module_level=True)

from tiny_models import save_tiny_grounding_dino, save_tiny_sam  # noqa: E402
from transformers.models.sam2_video.video_processing_sam2_video import Sam2VideoVideoProcessor  # noqa: E402

from every9d.errors import InputError, MissingDependencyError  # noqa: E402
from every9d.reconstruction import TextMaskConfig  # noqa: E402
from every9d.reconstruction.masks import Sam2VideoInputs, TextSegmenter  # noqa: E402

S = 64  # the tiny SAM2's square input size
H, W = 48, 72  # clip frames: not square, not S, so resizing and coordinate scaling matter


def tiny_sam2_config():
    # initializer_range 0.1: masks that vary over the frame and between frames; hidden sizes 128: the memory attention's key/value width (64) is fixed in transformers, and object
    # pointers are split into memory-width pieces, which needs a hidden size larger than 64
    hiera = dict(
        model_type="sam2_hiera_det_model",
        hidden_size=8,
        num_attention_heads=1,
        image_size=[S, S],
        blocks_per_stage=[1, 1, 2, 1],
        embed_dim_per_stage=[8, 16, 32, 64],
        num_attention_heads_per_stage=[1, 1, 1, 1],
        window_size_per_stage=[4, 4, 2, 2],
        global_attention_blocks=[3],
        window_positional_embedding_background_size=[2, 2],
        mlp_ratio=1.0,
    )
    vision = dict(
        model_type="sam2_vision_model",
        backbone_config=hiera,
        backbone_channel_list=[64, 32, 16, 8],
        backbone_feature_sizes=[[S // 4, S // 4], [S // 8, S // 8], [S // 16, S // 16]],
        fpn_hidden_size=128,
    )
    return tr.Sam2VideoConfig(
        vision_config=vision,
        prompt_encoder_config=dict(hidden_size=128, image_size=S, patch_size=16, mask_input_channels=4),
        mask_decoder_config=dict(
            hidden_size=128, mlp_dim=16, num_hidden_layers=1, num_attention_heads=1, iou_head_hidden_dim=8
        ),
        image_size=S,
        initializer_range=0.1,
        num_maskmem=3,
        memory_attention_hidden_size=128,
        memory_attention_num_layers=1,
        memory_attention_feed_forward_hidden_size=16,
        memory_attention_rope_feat_sizes=[S // 16, S // 16],
        memory_encoder_hidden_size=128,
        memory_encoder_output_channels=64,
        mask_downsampler_embed_dim=128,
        memory_fuser_embed_dim=128,
        memory_fuser_intermediate_dim=16,
    )


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Tiny Grounding DINO, SAM and SAM2-video folders, as a user's local weights would be."""
    root = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    save_tiny_grounding_dino(root / "gd", n_extra_words=22)
    save_tiny_sam(root / "sam")
    sam2 = tr.Sam2VideoModel(tiny_sam2_config())
    with torch.no_grad():  # random weights judge the object absent about half the time: masks would be all 0
        sam2.mask_decoder.pred_obj_score_head.proj_out.bias.fill_(5.0)
    sam2.save_pretrained(root / "sam2")
    Sam2VideoVideoProcessor(size={"height": S, "width": S}).save_pretrained(root / "sam2")
    return root


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models on a shared 2-core machine: one thread avoids oversubscription stalls (10 s -> 0.2 s)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def config(models, **kw):
    return TextMaskConfig(detector=str(models / "gd"), segmenter=str(models / "sam"), **kw)


@pytest.fixture(scope="module")
def seg(models):
    return TextSegmenter.from_pretrained(
        config(models, video_segmenter=str(models / "sam2"), box_threshold=0.0, text_threshold=0.0)
    )


def clip(n=5):
    """A bright square moving 8 px right per frame over a textured background, (H, W, 3) uint8."""
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        f = rng.integers(0, 60, (H, W, 3), dtype=np.uint8)
        f[12:32, 6 + 8 * i : 26 + 8 * i] = (230, 200, 40)
        frames.append(f)
    return frames


def direct_forward(model, pixels, start, box):
    """Masks (H, W) of frames start.. by calling Sam2VideoModel frame by frame (no propagation iterator)."""
    session = tr.Sam2VideoInferenceSession(video=pixels, video_height=H, video_width=W, dtype=torch.float32)
    corners = torch.tensor(np.reshape(box, (2, 2)) * [S / W, S / H], dtype=torch.float32).reshape(1, 1, 2, 2)
    session.add_point_inputs(
        session.obj_id_to_idx(7),
        start,
        {"point_coords": corners, "point_labels": torch.tensor([[[2, 3]]], dtype=torch.int32)},
    )
    session.obj_with_new_inputs = [7]
    out = {}
    with torch.no_grad():
        for i in range(start, len(pixels)):
            logits = model(session, frame_idx=i).pred_masks
            up = torch.nn.functional.interpolate(logits.float(), size=(H, W), mode="bilinear", align_corners=False)
            out[i] = torch.sigmoid(up[0, 0]).numpy()
    return out


def reference(model, frames, start, box):
    """Forward from `start`, and backward as forward tracking of the time-reversed clip."""
    pixels = Sam2VideoInputs(size=(S, S)).frames(frames)
    n = len(frames)
    ref = direct_forward(model, pixels, start, box)
    if start > 0:
        back = direct_forward(model, pixels.flip(0), n - 1 - start, box)
        ref.update({n - 1 - j: m for j, m in back.items() if n - 1 - j < start})
    return [ref[i] for i in range(n)]


def spy_calls(seg, monkeypatch):
    calls = []
    forward = seg.video_model.forward

    def spy(inference_session, frame_idx=None, reverse=False, **kw):
        calls.append((frame_idx, reverse))
        return forward(inference_session, frame_idx=frame_idx, reverse=reverse, **kw)

    monkeypatch.setattr(seg.video_model, "forward", spy)
    return calls


def test_tiny_sam2_loads_from_its_folder_through_the_real_code(seg):
    assert isinstance(seg.video_model, tr.Sam2VideoModel) and not seg.video_model.training
    assert seg.video_model.config.image_size == S
    assert seg.video_processor == Sam2VideoInputs(size=(S, S))  # the saved processor settings


def test_start_in_the_middle_propagates_both_ways(seg, monkeypatch):
    frames = clip()
    box = np.array([22.0, 12.0, 42.0, 32.0])  # the square on frame 2
    ref = reference(seg.video_model, frames, 2, box)
    monkeypatch.setattr(
        seg,
        "detect",
        lambda img, prompt: (  # the detector finds the object from frame 2 on
            (box[None], np.array([0.9])) if img is frames[2] else (np.zeros((0, 4)), np.zeros(0))
        ),
    )
    calls = spy_calls(seg, monkeypatch)
    out = seg.segment_video(frames, "box")
    assert calls == [(2, False), (3, False), (4, False), (2, True), (1, True), (0, True)]
    assert len(out) == 5
    for m in out:
        assert m.shape == (H, W) and m.dtype == np.float32 and np.all((m >= 0) & (m <= 1))
    # frames differ from each other, so equality below pins each mask to its own frame
    assert min(np.abs(out[i] - out[j]).max() for i in range(5) for j in range(i)) > 1e-4
    for i in range(5):
        np.testing.assert_allclose(out[i], ref[i], atol=1e-6, err_msg=f"frame {i}")


def test_start_at_frame_zero_with_the_real_detector(seg, monkeypatch):
    frames = clip()
    box = seg.detect(frames[0], "box")[0][0]  # thresholds 0: the tiny detector's best box on frame 0
    ref = reference(seg.video_model, frames, 0, box)
    calls = spy_calls(seg, monkeypatch)
    out = seg.segment_video(frames, "box")
    assert calls == [(i, False) for i in range(5)]  # nothing before frame 0: no backward pass
    assert [m.shape for m in out] == [(H, W)] * 5
    for i in range(5):
        np.testing.assert_allclose(out[i], ref[i], atol=1e-6, err_msg=f"frame {i}")


def test_frames_of_different_sizes_are_an_input_error(seg):
    frames = clip(2) + [np.zeros((H + 1, W, 3), np.uint8)]
    with pytest.raises(InputError, match=r"SAM2 video: frame 2 is uint8 \(49, 72, 3\), expected uint8 \(48, 72, 3\)"):
        seg._propagate_sam2(frames, 0, np.array([6.0, 12.0, 26.0, 32.0]))


def test_inputs_resize_normalise_and_scale_boxes():
    inputs = Sam2VideoInputs(size=(S, S))
    flat = np.empty((H, W, 3), np.uint8)
    flat[:] = (10, 128, 250)
    x = inputs.frames([flat, flat])
    assert tuple(x.shape) == (2, 3, S, S)
    want = (np.array([10, 128, 250]) / 255.0 - np.array(inputs.image_mean)) / np.array(inputs.image_std)
    np.testing.assert_allclose(x[1].numpy(), np.broadcast_to(want[:, None, None], (3, S, S)), atol=1e-5)
    img = np.random.default_rng(1).integers(0, 255, (S, S, 3), dtype=np.uint8)  # already S x S: not resampled
    want = (img / 255.0 - np.array(inputs.image_mean)) / np.array(inputs.image_std)
    np.testing.assert_allclose(inputs.frames([img])[0].permute(1, 2, 0).numpy(), want, atol=1e-5)
    # x scales by 64/72, y by 64/48
    np.testing.assert_allclose(inputs.box(np.array([9.0, 6.0, 36.0, 24.0]), H, W).reshape(4).numpy(), [8, 8, 32, 32])
    logits = torch.full((1, 1, S // 4, S // 4), 2.0)
    np.testing.assert_allclose(inputs.masks(logits, H, W), np.full((1, H, W), 1 / (1 + np.exp(-2.0))), rtol=1e-6)


def test_missing_or_mismatched_sam2_folder_is_one_sentence(models, tmp_path):
    with pytest.raises(MissingDependencyError, match=r"^SAM2 video: weights '.*nope' are not available locally .*\.$"):
        TextSegmenter.from_pretrained(config(models, video_segmenter=str(tmp_path / "nope")))
    no_proc = tmp_path / "no_proc"
    no_proc.mkdir()
    for f in ("config.json", "model.safetensors"):
        shutil.copy(models / "sam2" / f, no_proc / f)
    with pytest.raises(MissingDependencyError, match="SAM2 video processor: .* not available locally"):
        TextSegmenter.from_pretrained(config(models, video_segmenter=str(no_proc)))
    Sam2VideoVideoProcessor(size={"height": 32, "width": 32}).save_pretrained(no_proc)
    with pytest.raises(InputError, match=r"processor size \(32, 32\) does not match the model's image_size \(64, 64\)"):
        TextSegmenter.from_pretrained(config(models, video_segmenter=str(no_proc)))


def test_default_sam2_id_not_cached_falls_back_to_per_frame_sam(models):
    from huggingface_hub import try_to_load_from_cache

    default = TextMaskConfig().video_segmenter
    if isinstance(try_to_load_from_cache(default, "config.json"), str):
        pytest.skip(f"{default} is in the Hugging Face cache")
    seg = TextSegmenter.from_pretrained(config(models))
    assert seg.video_model is None and seg.video_processor is None
