"""The DDP code path of `every9d.model.training.train` on CPU: two spawned processes with gloo.

Two ranks with half-batches each must train the same weights as one process with the full batches
(DDP averages the ranks' gradients, the losses are means over equal-size halves, and a sample's
forward pass does not depend on the rest of its batch)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_samples as ss  # noqa: E402

from every9d.model.config import TrainConfig, tiny_model_config  # noqa: E402


def _halves(batch: dict, k: int) -> tuple[dict, dict]:
    take = lambda sl: {key: (v[sl] if hasattr(v, "shape") or isinstance(v, list) else v) for key, v in batch.items()}  # noqa: E731
    return take(slice(0, k)), take(slice(k, 2 * k))


@pytest.mark.slow
def test_two_gloo_ranks_train_like_one_process_with_the_full_batch(tmp_path):
    from every9d.model.distributed import launch
    from every9d.model.runs import read_checkpoint
    from every9d.model.training import InMemoryBatches, train

    root = ss.tiny_world(tmp_path / "w", categories=("mug",), videos=1, frames=8)
    full = ss.make_batches(ss.world_samples(root, test_videos=0, max_size=64), 8, 64)[:1]
    halves = [h for b in full for h in _halves(b, 4)]  # rank r takes halves r, r + 2, ... (InMemoryBatches)
    mcfg = tiny_model_config()
    tcfg = TrainConfig(steps=2, batch_size=4, lr=1e-3, progress=False, device="cpu", checkpoint_every=1000)
    launch(train, 2, (InMemoryBatches(halves), tmp_path / "ddp", mcfg, tcfg), backend="gloo")
    train(full, tmp_path / "single", mcfg, tcfg)
    a, b = read_checkpoint(tmp_path / "ddp"), read_checkpoint(tmp_path / "single")
    assert a["step"] == b["step"] == 2
    from every9d.model.network import PoseNet

    torch.manual_seed(tcfg.seed)
    init = PoseNet(mcfg).trainable_state_dict()  # the weights both runs started from
    # what a DDP without gradient averaging would train on rank 0: its own half of the batch alone
    train(InMemoryBatches(halves[:1]), tmp_path / "half", mcfg, tcfg)
    c = read_checkpoint(tmp_path / "half")
    moved, off, off_half, total = 0, 0, 0, 0
    for k in a["model"]:
        d = (a["model"][k] - b["model"][k]).abs()
        # AdamW divides each gradient element by its own magnitude, so an element whose gradient is ~0 can move
        # by up to lr per step either way on summation-order noise alone (seen: 1.5e-3 on an AMD EPYC, in 4% of
        # the elements of the sparse convolutions' kernels); all others agree to 2e-5.
        assert float(d.max()) <= 2 * tcfg.steps * tcfg.lr * 1.01, k  # two runs moving apart by lr per step at most
        off, total = off + int((d > 2e-5).sum()), total + d.numel()
        off_half += int(((c["model"][k] - b["model"][k]).abs() > 2e-5).sum())
        moved += int(not torch.allclose(a["model"][k], init[k]))
    # the ranks' averaged gradients, not one rank's own: far closer to the full batch than half a batch is
    assert off < 0.1 * total and off < 0.25 * off_half, (off, off_half, total)
    assert moved > len(a["model"]) // 2  # training changed the weights (the comparison is not vacuous)
    log = (tmp_path / "ddp" / "losses.jsonl").read_text().splitlines()
    assert len(log) == 2
