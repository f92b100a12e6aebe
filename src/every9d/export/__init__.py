"""The dataset as a product: what `every9d export` writes and how people read it back.

- `inputs`: the plain typed input of an export (`ExportVideo`, `ExportInput`, `ExportOptions`), fed
  by whoever owns the accepted poses (the pipeline's workspace).
- `dataset.export_dataset(inp, out_dir, options) -> ExportReport`: writes DIR (see docs/export-format.md):
  poses.jsonl, videos.jsonl, frames.parquet, gt/{train,test}.jsonl, split.json, shards/, sidecar/, stats.json.
- `split`: the paper's train/test split (deterministic, stable on re-export).
- `crops`: square mask crops and the intrinsics of the stored crop.
- `shards`: the WebDataset sample format (docs/export-format.md), its writer and reader.
- `table`: the frames.parquet schema and its streaming writer.
- `sidecar`: per-sequence canonical poses for CO3D/uCO3D users and the helper that applies them.
- `sampling`: the exact per-epoch split of shards across DDP ranks and DataLoader workers.
- `loader`: a PyTorch IterableDataset over the shards and `collate` (needs torch).
- `stats`: the dataset's figures (viewpoint Mollweide histograms, categories, verification).

Nothing heavy is imported here: pyarrow, webdataset and torch load inside the modules that need them.
"""
