"""Tiny randomly initialised Grounding DINO and SAM models of the real transformers classes, saved
with save_pretrained as a user's local weights would be (shared by the neural reconstruction tests)."""

from __future__ import annotations

from pathlib import Path

SPECIAL_WORDS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "box", "a", "mug", "cat"]


def save_tiny_grounding_dino(folder: Path, n_extra_words: int = 54) -> Path:
    """A 2-decoder-layer Grounding DINO (Swin + BERT) with its processor; returns `folder`."""
    import transformers as tr

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    words = SPECIAL_WORDS + [f"w{i}" for i in range(n_extra_words)]
    swin = tr.SwinConfig(
        image_size=64,
        patch_size=4,
        embed_dim=8,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 1, 1],
        window_size=4,
        out_features=["stage2", "stage3", "stage4"],
    )
    bert = tr.BertConfig(
        vocab_size=len(words),
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=32,
        max_position_embeddings=64,
    )
    cfg = tr.GroundingDinoConfig(
        backbone_config=swin,
        text_config=bert,
        d_model=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        num_queries=8,
        num_feature_levels=3,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=32,
        use_timm_backbone=False,
    )
    vocab = folder.parent / f"{folder.name}-vocab.txt"
    vocab.write_text("\n".join(words))
    tr.GroundingDinoForObjectDetection(cfg).save_pretrained(folder)
    tr.GroundingDinoProcessor(
        image_processor=tr.GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 96}),
        tokenizer=tr.BertTokenizer(str(vocab)),
    ).save_pretrained(folder)
    return folder


def save_tiny_sam(folder: Path) -> Path:
    """A one-layer SAM at 64 px with its processor; returns `folder`."""
    import transformers as tr

    cfg = tr.SamConfig(
        vision_config=dict(
            hidden_size=16,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=16,
            image_size=64,
            patch_size=8,
            output_channels=8,
            global_attn_indexes=[0],
            mlp_dim=16,
            window_size=0,
            num_pos_feats=4,
        ),
        prompt_encoder_config=dict(
            hidden_size=8, image_size=64, patch_size=8, mask_input_channels=4, image_embedding_size=8
        ),
        mask_decoder_config=dict(
            hidden_size=8, num_hidden_layers=1, num_attention_heads=1, mlp_dim=16, iou_head_hidden_dim=8
        ),
    )
    tr.SamModel(cfg).save_pretrained(folder)
    tr.SamProcessor(
        image_processor=tr.SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})
    ).save_pretrained(folder)
    return Path(folder)
