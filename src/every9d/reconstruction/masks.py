"""Object masks of the sampled frames: the dataset's, or text-prompted segmentation.

Text-prompted (the paper uses LangSAM = Grounding DINO + SAM, stabilised over time with XMem):
Grounding DINO finds boxes for the prompt (the category name by default) on the first frame; SAM2's
video predictor propagates the object through the frames when `transformers.Sam2VideoModel` and its
weights are available; otherwise every frame is segmented by SAM, prompted with the box of the previous
frame's mask (re-detecting with Grounding DINO every `redetect_every` frames, and when the mask is
lost). Weights are loaded from a local path or the Hugging Face cache only (`local_files_only=True`).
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
            raise InputError(f"sequence {seq.video_id}: mask of frame {seq.image_id(i)} has shape {m.shape}, expected (H, W)")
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
    """`cls.from_pretrained(name_or_path, local_files_only=True)` or one sentence saying what is missing."""
    try:
        return cls.from_pretrained(name_or_path, local_files_only=True, **kwargs)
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
    tiny randomly initialised models of the same classes).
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
    def from_pretrained(cls, config: TextMaskConfig, device: str = "cpu") -> "TextSegmenter":
        tr = require("transformers", "neural", "text-prompted segmentation")
        det = load_pretrained(tr.GroundingDinoForObjectDetection, config.detector, "Grounding DINO")
        det_proc = load_pretrained(tr.AutoProcessor, config.detector, "Grounding DINO processor")
        sam = load_pretrained(tr.SamModel, config.segmenter, "SAM")
        sam_proc = load_pretrained(tr.SamProcessor, config.segmenter, "SAM processor")
        vid = vid_proc = None
        if config.video_segmenter and hasattr(tr, "Sam2VideoModel"):
            try:
                vid = load_pretrained(tr.Sam2VideoModel, config.video_segmenter, "SAM2 video")
                vid_proc = load_pretrained(tr.Sam2VideoProcessor, config.video_segmenter, "SAM2 video processor")
            except MissingDependencyError:
                vid = vid_proc = None  # per-frame SAM with box tracking is the documented fallback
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
        """SAM2 video predictor: box prompt on frame `start`, propagated forwards and backwards."""
        import torch

        proc, model = self.video_processor, self.video_model
        H, W = images[0].shape[:2]
        out: list[np.ndarray] = [np.zeros((H, W), np.float32) for _ in images]
        for reverse in (False, True):
            session = proc.init_video_session(video=list(images), inference_device=self.device)
            proc.add_inputs_to_inference_session(
                inference_session=session, frame_idx=start, obj_ids=1, input_boxes=[[box.tolist()]]
            )
            with torch.no_grad():
                for o in model.propagate_in_video_iterator(session, start_frame_idx=start, reverse=reverse):
                    m = proc.post_process_masks([o.pred_masks], original_sizes=[[H, W]], binarize=False)[0]
                    out[o.frame_idx] = torch.sigmoid(m[0, 0].float()).cpu().numpy().astype(np.float32)
            if start == 0:
                break
        return out
