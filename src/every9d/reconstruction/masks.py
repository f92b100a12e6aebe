"""Object masks of the sampled frames: the dataset's, or text-prompted segmentation.

Text-prompted (the paper uses LangSAM = Grounding DINO + SAM, stabilised over time with XMem):
Grounding DINO finds boxes for the prompt (the category name by default) on the first frame; SAM2's
video predictor propagates the object through the frames when `transformers.Sam2VideoModel` and its
weights are available; otherwise every frame is segmented by SAM, prompted with the box of the previous
frame's mask (re-detecting with Grounding DINO every `redetect_every` frames, and when the mask is
lost). Weights are loaded from a local path or the Hugging Face cache only (`local_files_only=True`).

SAM2: the default `video_segmenter` id falls back to per-frame SAM when its weights are not cached; a
`video_segmenter` the user set explicitly must load, or it is an error. transformers' SAM2 processors
require torchvision, which this project does not depend on, so `Sam2VideoInputs` applies the saved
processor settings (resize, rescale, normalise; box and mask coordinates) in plain torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from every9d.data.sequence import Sequence
from every9d.errors import InputError, MissingDependencyError, require
from every9d.reconstruction.config import ReconstructionConfig, TextMaskConfig


def dataset_masks(seq: Sequence) -> list[np.ndarray]:
    """The sequence's own masks, (H, W) float32 in [0, 1] per frame."""
    if seq.masks is None:
        raise InputError(f"sequence {seq.video_id}: has no masks; use mask_source='text' to segment by prompt")
    out = []
    for i in range(len(seq)):
        m = np.asarray(seq.mask(i), dtype=np.float32)
        if m.ndim == 3:
            m = m[..., 0]
        if m.ndim != 2:
            raise InputError(
                f"sequence {seq.video_id}: mask of frame {seq.image_id(i)} has shape {m.shape}, expected (H, W)"
            )
        if m.max(initial=0) > 1.0 + 1e-6:  # 8-bit masks
            m = m / 255.0
        out.append(m)
    return out


def get_masks(seq: Sequence, config: ReconstructionConfig) -> list[np.ndarray]:
    """Masks of every frame of `seq` following `config.mask_source`."""
    if config.mask_source == "dataset":
        return dataset_masks(seq)
    prompt = config.text_masks.prompt or seq.category
    if not prompt:
        raise InputError(f"sequence {seq.video_id}: mask_source='text' needs a prompt (the sequence has no category)")
    segmenter = TextSegmenter.from_pretrained(config.text_masks, device=config.device)
    return segmenter.segment_video([seq.image(i) for i in range(len(seq))], prompt)


def load_pretrained(cls: Any, name_or_path: str, what: str, **kwargs):
    """`cls.from_pretrained(name_or_path, local_files_only=True)` or one sentence saying what is missing.
    Loaded once per process (`every9d.cache.shared_model`): every model of the reconstruction stage
    (Grounding DINO, SAM, SAM2, Depth Anything) comes through here."""
    from every9d.cache import shared_model

    key = {"class": f"{cls.__module__}.{cls.__qualname__}", "name": str(name_or_path), "kwargs": kwargs}
    try:
        return shared_model(
            "transformers", key, lambda: cls.from_pretrained(name_or_path, local_files_only=True, **kwargs)
        )
    except (OSError, ValueError) as exc:
        raise MissingDependencyError(
            f"{what}: weights '{name_or_path}' are not available locally (give a local folder or put them in "
            f"the Hugging Face cache; nothing is downloaded) ({type(exc).__name__})."
        ) from exc


def box_from_mask(mask: np.ndarray, threshold: float = 0.5) -> np.ndarray | None:
    """Tight box [x0, y0, x1, y1] (pixel edges) of mask > threshold, or None if empty."""
    ys, xs = np.nonzero(mask > threshold)
    if len(xs) == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)


@dataclass
class TextSegmenter:
    """Grounding DINO (boxes from text) + SAM (masks from boxes) [+ SAM2 video propagation].

    Build with `from_pretrained(TextMaskConfig)` or directly from model/processor objects (tests use
    tiny randomly initialised models of the same classes). `video_model` is a transformers
    Sam2VideoModel and `video_processor` its `Sam2VideoInputs`; without them videos are tracked by
    per-frame SAM.
    """

    detector: Any
    detector_processor: Any
    segmenter: Any
    segmenter_processor: Any
    video_model: Any = None
    video_processor: Any = None
    config: TextMaskConfig = None
    device: str = "cpu"

    def __post_init__(self):
        self.config = self.config or TextMaskConfig()

    @classmethod
    def from_pretrained(cls, config: TextMaskConfig, device: str = "cpu") -> TextSegmenter:
        tr = require("transformers", "neural", "text-prompted segmentation")
        det = load_pretrained(tr.GroundingDinoForObjectDetection, config.detector, "Grounding DINO")
        det_proc = load_pretrained(tr.AutoProcessor, config.detector, "Grounding DINO processor")
        sam = load_pretrained(tr.SamModel, config.segmenter, "SAM")
        sam_proc = load_pretrained(tr.SamProcessor, config.segmenter, "SAM processor")
        vid = vid_proc = None
        if config.video_segmenter:
            try:
                vid, vid_proc = load_sam2_video(config.video_segmenter)
            except MissingDependencyError:
                if config.video_segmenter != TextMaskConfig().video_segmenter:
                    raise  # asked for by name: not finding it is an error, not a silent downgrade
                # the default id not being cached: per-frame SAM with box tracking is the documented fallback
        seg = cls(det, det_proc, sam, sam_proc, vid, vid_proc, config, device)
        for m in (seg.detector, seg.segmenter, seg.video_model):
            if m is not None:
                m.to(device).eval()
        return seg

    def detect(self, image: np.ndarray, prompt: str) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (K, 4) xyxy in pixels of `image` (H, W, 3) uint8 and their scores (K,), best first."""
        import torch
        from PIL import Image

        text = prompt.strip().lower()
        text = text if text.endswith(".") else text + "."  # Grounding DINO expects "a. b." phrases
        inputs = self.detector_processor(images=Image.fromarray(image), text=text, return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.detector(**inputs)
        res = self.detector_processor.post_process_grounded_object_detection(
            out,
            inputs["input_ids"],
            threshold=self.config.box_threshold,
            text_threshold=self.config.text_threshold,
            target_sizes=[image.shape[:2]],
        )[0]
        boxes = res["boxes"].detach().cpu().numpy().reshape(-1, 4).astype(np.float64)
        scores = res["scores"].detach().cpu().numpy().reshape(-1).astype(np.float64)
        order = np.argsort(-scores)
        return boxes[order], scores[order]

    def segment(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """SAM masks (K, H, W) float32 probabilities for boxes (K, 4) xyxy in pixels of `image`."""
        import torch
        from PIL import Image

        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        H, W = image.shape[:2]
        if len(boxes) == 0:
            return np.zeros((0, H, W), np.float32)
        inputs = self.segmenter_processor(
            images=Image.fromarray(image), input_boxes=[boxes.tolist()], return_tensors="pt"
        ).to(self.device)
        with torch.no_grad():
            out = self.segmenter(**inputs, multimask_output=False)
        masks = self.segmenter_processor.image_processor.post_process_masks(
            out.pred_masks.cpu(), inputs["original_sizes"].cpu(), inputs["reshaped_input_sizes"].cpu(), binarize=False
        )[0]  # (K, 1, H, W) logits
        return torch.sigmoid(masks[:, 0].float()).numpy().astype(np.float32)

    def _first_box(self, image: np.ndarray, prompt: str) -> np.ndarray | None:
        boxes, _ = self.detect(image, prompt)
        return boxes[0] if len(boxes) else None

    def segment_video(self, images: list[np.ndarray], prompt: str) -> list[np.ndarray]:
        """Masks (H, W) float32 of the prompted object in every frame (zeros where it is not found)."""
        if not images:
            return []
        start, box = 0, None
        for start, img in enumerate(images):  # first frame where the detector finds the object
            box = self._first_box(img, prompt)
            if box is not None:
                break
        if box is None:
            return [np.zeros(img.shape[:2], np.float32) for img in images]
        if self.video_model is not None and self.video_processor is not None:
            return self._propagate_sam2(images, start, box)
        return self._track_with_boxes(images, start, box, prompt)

    def _track_with_boxes(self, images, start: int, box: np.ndarray, prompt: str) -> list[np.ndarray]:
        """Per-frame SAM prompted by the previous frame's mask box, forwards then backwards from `start`."""
        out: list[np.ndarray | None] = [None] * len(images)
        every = self.config.redetect_every

        def run(order, first_box):
            b = first_box
            for n, i in enumerate(order):
                if b is None or (every and n and n % every == 0):
                    b = self._first_box(images[i], prompt) if b is None or every else b
                if b is None:
                    out[i] = np.zeros(images[i].shape[:2], np.float32)
                    continue
                m = self.segment(images[i], b[None])[0]
                out[i] = m
                nb = box_from_mask(m)
                b = nb if nb is not None else None

        run(list(range(start, len(images))), box)
        if start > 0:
            run(list(range(start - 1, -1, -1)), box_from_mask(out[start]) if out[start] is not None else box)
        return [m for m in out]

    def _propagate_sam2(self, images, start: int, box: np.ndarray) -> list[np.ndarray]:
        """SAM2 video predictor: box prompt on frame `start`, propagated forwards then backwards.

        Returns one (H, W) float32 probability mask per frame at the frames' own size.
        """
        import torch

        tr = require("transformers", "neural", "SAM2 video propagation")
        inputs, model = self.video_processor, self.video_model
        H, W = _video_size(images)
        dtype = next(model.parameters()).dtype
        session = tr.Sam2VideoInferenceSession(
            video=inputs.frames(images).to(dtype),
            video_height=H,
            video_width=W,
            inference_device=self.device,
            inference_state_device=self.device,
            video_storage_device="cpu",
            dtype=dtype,
        )
        out: list[np.ndarray | None] = [None] * len(images)

        def run(reverse: bool):
            add_box_prompt(session, start, inputs.box(box, H, W))
            for o in model.propagate_in_video_iterator(session, start_frame_idx=start, reverse=reverse):
                if out[o.frame_idx] is None:  # `start` comes first in both directions, identically
                    out[o.frame_idx] = inputs.masks(o.pred_masks, H, W)[0]

        with torch.no_grad():
            run(reverse=False)
            if start > 0:
                # The forward pass's memories of frames after `start` would condition the backward pass;
                # without them it is the exact time-mirror of the forward pass.
                session.reset_tracking_data()
                run(reverse=True)
        missing = [i for i, m in enumerate(out) if m is None]
        if missing:
            raise RuntimeError(f"SAM2 propagation skipped frames {missing} of {len(images)}")
        return out


def _video_size(images) -> tuple[int, int]:
    """(H, W) shared by all frames (H, W, 3) uint8; SAM2 tracks in one video frame size."""
    H, W = np.asarray(images[0]).shape[:2]
    for i, img in enumerate(images):
        img = np.asarray(img)
        if img.shape != (H, W, 3) or img.dtype != np.uint8:
            raise InputError(
                f"SAM2 video: frame {i} is {img.dtype} {img.shape}, expected uint8 ({H}, {W}, 3) like frame 0"
            )
    return int(H), int(W)


def add_box_prompt(session: Any, frame_idx: int, box_points: Any, obj_id: int = 1) -> None:
    """Put a box (1, 1, 2, 2) in the model's input frame on `frame_idx` of a Sam2VideoInferenceSession.

    What Sam2VideoProcessor.add_inputs_to_inference_session does for one box: SAM2 encodes a box as
    its two corners with point labels 2 (top-left) and 3 (bottom-right).
    """
    import torch

    obj_idx = session.obj_id_to_idx(obj_id)
    labels = torch.tensor([[[2, 3]]], dtype=torch.int32)
    session.add_point_inputs(obj_idx, frame_idx, {"point_coords": box_points, "point_labels": labels})
    session.remove_mask_inputs(obj_idx, frame_idx)
    session.obj_with_new_inputs = [obj_id]


@dataclass
class Sam2VideoInputs:
    """The parts of transformers' Sam2VideoProcessor that box-prompted propagation uses, in plain torch.

    `size` is the square (height, width) the model sees (its config's image_size); mean/std are per
    channel of the rescaled image. Build with `from_pretrained` from a saved processor configuration.
    """

    size: tuple[int, int] = (1024, 1024)
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    rescale_factor: float = 1.0 / 255.0
    do_resize: bool = True
    do_rescale: bool = True
    do_normalize: bool = True

    @classmethod
    def from_pretrained(cls, name_or_path: str) -> Sam2VideoInputs:
        """Settings of the processor saved at `name_or_path` (video_preprocessor_config.json, or the
        processor_config.json / preprocessor_config.json fallbacks transformers resolves)."""
        # The video processor class only reads its configuration here; running it needs torchvision.
        try:
            from transformers.models.sam2_video.video_processing_sam2_video import Sam2VideoVideoProcessor
        except ImportError as exc:
            raise MissingDependencyError(
                f"SAM2 video processor: this transformers cannot read SAM2 processor settings ({exc})."
            ) from exc

        vp = load_pretrained(Sam2VideoVideoProcessor, name_or_path, "SAM2 video processor")
        return cls(
            size=(int(vp.size["height"]), int(vp.size["width"])),
            image_mean=tuple(float(v) for v in np.broadcast_to(vp.image_mean, 3)),
            image_std=tuple(float(v) for v in np.broadcast_to(vp.image_std, 3)),
            rescale_factor=float(vp.rescale_factor),
            do_resize=bool(vp.do_resize),
            do_rescale=bool(vp.do_rescale),
            do_normalize=bool(vp.do_normalize),
        )

    def frames(self, images) -> Any:
        """Model input (T, 3, S, S) float32 of frames (H, W, 3) uint8."""
        import torch
        import torch.nn.functional as F

        x = torch.from_numpy(np.stack([np.asarray(im) for im in images])).permute(0, 3, 1, 2).float()
        if self.do_resize and tuple(x.shape[-2:]) != self.size:
            # like torchvision's antialiased bilinear resize of uint8 frames, which rounds back to uint8
            x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False, antialias=True)
            x = x.round().clamp(0, 255)
        if self.do_rescale:
            x = x * self.rescale_factor
        if self.do_normalize:
            x = (x - torch.tensor(self.image_mean)[:, None, None]) / torch.tensor(self.image_std)[:, None, None]
        return x.contiguous()

    def box(self, box: np.ndarray, H: int, W: int) -> Any:
        """Box [x0, y0, x1, y1] in pixels of an (H, W) frame as corner points (1, 1, 2, 2) in the model frame."""
        import torch

        scale = np.array([self.size[1] / W, self.size[0] / H] * 2)
        pts = np.asarray(box, dtype=np.float64).reshape(4) * scale
        return torch.tensor(pts, dtype=torch.float32).reshape(1, 1, 2, 2)

    def masks(self, pred_masks: Any, H: int, W: int) -> np.ndarray:
        """Probabilities (N, H, W) float32 from SAM2 mask logits (N, 1, h, w) at the model's resolution."""
        import torch
        import torch.nn.functional as F

        up = F.interpolate(pred_masks.float().cpu(), size=(H, W), mode="bilinear", align_corners=False)
        return torch.sigmoid(up[:, 0]).numpy().astype(np.float32)


def load_sam2_video(name_or_path: str) -> tuple[Any, Sam2VideoInputs]:
    """Sam2VideoModel and its input settings from a local folder / the HF cache, or one sentence why not."""
    tr = require("transformers", "neural", "SAM2 video propagation")
    if not hasattr(tr, "Sam2VideoModel"):
        raise MissingDependencyError(
            f"SAM2 video: the installed transformers {tr.__version__} has no Sam2VideoModel (it needs >= 4.56)."
        )
    model = load_pretrained(tr.Sam2VideoModel, name_or_path, "SAM2 video")
    inputs = Sam2VideoInputs.from_pretrained(name_or_path)
    image_size = model.config.image_size
    image_size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    if inputs.size != image_size:
        raise InputError(
            f"SAM2 video '{name_or_path}': processor size {inputs.size} does not match the model's image_size "
            f"{image_size}"
        )
    return model, inputs
