"""DINOv2 / DINOv3 ViT backends (transformers `Dinov2Model`, `DINOv3ViTModel`).

Weights come from a local folder (`path=...`, a `save_pretrained` directory) or from the user's
Hugging Face hub cache (`model_id=...`, loaded with `local_files_only=True`: nothing is downloaded).
The token sequence is [CLS, registers..., patches...]; dense = the patch tokens (after the final
layer norm) reshaped row-major to the (H'/p, W'/p) patch grid, global = the CLS token ("cls",
default) or the mean patch token ("mean").
"""

from __future__ import annotations

from pathlib import Path

from every9d.errors import InputError, MissingDependencyError, require
from every9d.features.backends import Extractor


def load_vit(model_class: str, name: str, path: str | None, model_id: str):
    """A transformers ViT (`Dinov2Model`, `DINOv3ViTModel`) from a local folder or the local hub cache only."""
    transformers = require("transformers", "neural", f"the {name} backend")
    cls = getattr(transformers, model_class)
    source = str(path) if path else model_id
    if path and not Path(path).is_dir():
        raise InputError(f"{name}: weights folder {path} does not exist (expected a save_pretrained directory)")
    try:
        return cls.from_pretrained(source, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise MissingDependencyError(
            f"{name}: weights {source!r} are not available offline (not a local folder and not in the "
            f"Hugging Face hub cache); download them once with `huggingface-cli download {model_id}` or pass "
            f"backend option path=<folder> ({type(exc).__name__})."
        ) from exc


def vit_layout(model) -> tuple[int, int, int]:
    """(patch size, hidden size, number of prefix tokens: CLS + registers) of a transformers ViT."""
    cfg = model.config
    p = cfg.patch_size if isinstance(cfg.patch_size, int) else cfg.patch_size[0]
    return int(p), int(cfg.hidden_size), 1 + int(getattr(cfg, "num_register_tokens", 0) or 0)


def patch_grid(tokens, n_prefix: int, h: int, w: int, what: str = "vit"):
    """Token sequence (B, n_prefix + h*w, D) -> patch feature map (B, D, h, w), row-major on the grid."""
    patches = tokens[:, n_prefix:]
    if patches.shape[1] != h * w:
        raise RuntimeError(f"{what}: expected {h}x{w} patch tokens, got {patches.shape[1]}")
    return patches.reshape(tokens.shape[0], h, w, -1).permute(0, 3, 1, 2)


class _ViTExtractor(Extractor):
    model_class = ""
    default_model_id = ""

    def __init__(
        self,
        image_size: int = 224,
        device: str = "cpu",
        batch_size: int = 16,
        path: str | None = None,
        model_id: str | None = None,
        global_pool: str = "cls",
        model=None,
    ):
        if global_pool not in ("cls", "mean"):
            raise InputError(f"{self.name}: global_pool must be 'cls' or 'mean', got {global_pool!r}")
        self.model = (
            model
            if model is not None
            else load_vit(self.model_class, self.name, path, model_id or self.default_model_id)
        )
        p, dim, self.n_prefix = vit_layout(self.model)
        self.size_multiple = self.stride = p
        super().__init__(image_size=image_size, device=device, batch_size=batch_size)
        self.dim = self.global_dim = dim
        self.global_pool = global_pool
        self.model = self.model.to(self.device).eval()

    def _forward(self, x, want_dense: bool, want_global: bool):
        tokens = self.model(pixel_values=x).last_hidden_state  # (B, n_prefix + h*w, D), final layer norm applied
        B, _, H, W = x.shape
        h, w = H // self.stride, W // self.stride
        dense = patch_grid(tokens, self.n_prefix, h, w, self.name) if want_dense else None
        glob = None
        if want_global:
            glob = tokens[:, 0] if self.global_pool == "cls" else tokens[:, self.n_prefix :].mean(dim=1)
        return dense, glob

    def describe(self) -> dict:
        return {**super().describe(), "global_pool": self.global_pool, "patch_size": self.stride}


class Dinov2Extractor(_ViTExtractor):
    name = "dinov2"
    model_class = "Dinov2Model"
    default_model_id = "facebook/dinov2-small"


class Dinov3Extractor(_ViTExtractor):
    name = "dinov3"
    model_class = "DINOv3ViTModel"
    default_model_id = "facebook/dinov3-vits16-pretrain-lvd1689m"
