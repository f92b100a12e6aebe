"""The monocular 9D pose baseline of the paper, and one step past it (symmetry-aware training).

Modules (torch is imported by each, not by this package):
- `config`: ModelConfig (EncoderConfig, PointConfig), TrainConfig, LossConfig.
- `encoders`: ImageEncoder (efficientnet-lite0, DINOv2/v3 through `every9d.features`).
- `points`: the LitePT-style point backbone in pure PyTorch (sparse convolutions on a voxel grid,
  PointROPE attention through scaled_dot_product_attention); why not LitePT's code: see its docstring.
- `fusion`: pixel sampling, back-projection with depth, median/IQR point normalisation.
- `network`: PoseNet (the 12-number head), parameter counts.
- `losses`: geodesic rotation (plain or symmetry-aware) + L1 translation and size.
- `training`: `train(data, out, ...)` with resumable checkpoints, loss log and plot, DDP, mixed batches.
- `inference`: `predict(model, batches)` -> evaluator records; `runs.load_model(RUN)`.
- `data`: batches from the export's shards; `baseline`: the per-category mean pose.
"""

from every9d.model.config import EncoderConfig, LossConfig, ModelConfig, PointConfig, TrainConfig, tiny_model_config

__all__ = ["EncoderConfig", "LossConfig", "ModelConfig", "PointConfig", "TrainConfig", "tiny_model_config"]
