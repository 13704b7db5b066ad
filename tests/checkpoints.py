"""Tiny randomly initialised checkpoints in the published formats (no real weights can be had offline).

Torch state dicts with the released parameter names (SuperPoint `superpoint_v1.pth`, LightGlue, NetVLAD's
`{"state_dict": ...}` Pitts30k checkpoints) and transformers model folders written by `save_pretrained` (model,
config and processor, as on the Hub) for GroundingDINO, SAM and Depth Anything, shrunk to a few layers.
"""

from __future__ import annotations

from pathlib import Path

import torch

TOKENS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "building", "facade", "a", "the"]


def superpoint_checkpoint(path: Path, seed: int = 0) -> Path:
    """SuperPointNet's state dict (the released superpoint_v1.pth layout) with random weights."""
    from spotter.vision.features.superpoint import superpoint_net

    torch.manual_seed(seed)
    torch.save(superpoint_net().state_dict(), path)
    return path


def lightglue_checkpoint(path: Path, features: str = "superpoint", seed: int = 0) -> Path:
    """kornia LightGlue with the preset architecture of `features`, random weights, as a state dict."""
    from kornia.feature import LightGlue

    torch.manual_seed(seed)
    preset = {k: v for k, v in LightGlue.features[features].items() if k != "weights"}
    torch.save(LightGlue(features=None, **preset).state_dict(), path)
    return path


def netvlad_checkpoint(path: Path, clusters: int = 4, pca_dim: int = 32, seed: int = 0) -> Path:
    """NetVLAD-VGG16 (+ WPCA) as the Pitts30k checkpoints hold it ({"state_dict": ...}), random weights."""
    from spotter.vision.globaldesc.netvlad import netvlad_net

    torch.manual_seed(seed)
    torch.save({"state_dict": netvlad_net(clusters, pca_dim).state_dict()}, path)
    return path


def grounding_dino_folder(folder: Path, seed: int = 0) -> Path:
    """A two-layer GroundingDINO (Swin backbone, BERT text encoder) with its processor and a 10-word vocabulary."""
    import transformers as tf

    torch.manual_seed(seed)
    folder.mkdir(parents=True, exist_ok=True)
    vocab = folder / "vocab.txt"
    vocab.write_text("\n".join(TOKENS) + "\n")
    swin = tf.SwinConfig(
        embed_dim=16,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 1, 1],
        window_size=7,
        image_size=224,
        out_features=["stage2", "stage3", "stage4"],
    )
    text = tf.BertConfig(
        vocab_size=len(TOKENS),
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        max_position_embeddings=64,
    )
    config = tf.GroundingDinoConfig(
        backbone_config=swin,
        text_config=text,
        d_model=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        num_queries=20,
        num_feature_levels=3,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=16,
    )
    tf.GroundingDinoForObjectDetection(config).save_pretrained(folder)
    images = tf.GroundingDinoImageProcessorPil(size={"shortest_edge": 224, "longest_edge": 320})
    tf.GroundingDinoProcessor(image_processor=images, tokenizer=tf.BertTokenizerFast(str(vocab))).save_pretrained(
        folder
    )
    return folder


def sam_folder(folder: Path, seed: int = 0) -> Path:
    """A two-layer SAM (ViT image encoder at 256 px, prompt encoder, mask decoder) with its processor."""
    import transformers as tf
    from transformers.models.sam.configuration_sam import SamMaskDecoderConfig, SamPromptEncoderConfig, SamVisionConfig

    torch.manual_seed(seed)
    vision = SamVisionConfig(
        hidden_size=32,
        output_channels=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=256,
        patch_size=16,
        mlp_dim=64,
        global_attn_indexes=[1],
        window_size=4,
        num_pos_feats=8,
    )
    prompt = SamPromptEncoderConfig(hidden_size=16, image_size=256, patch_size=16, mask_input_channels=4)
    decoder = SamMaskDecoderConfig(hidden_size=16, num_hidden_layers=2, num_attention_heads=2, mlp_dim=32)
    config = tf.SamConfig(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder)
    tf.SamModel(config).save_pretrained(folder)
    images = tf.SamImageProcessorPil(size={"longest_edge": 256}, pad_size={"height": 256, "width": 256})
    tf.SamProcessor(image_processor=images).save_pretrained(folder)
    return folder


def depth_anything_folder(folder: Path, kind: str = "metric", seed: int = 0) -> Path:
    """A four-layer Depth Anything (DINOv2 backbone at 56 px) with its image processor; `kind` metric or relative."""
    import transformers as tf

    torch.manual_seed(seed)
    backbone = tf.Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=56,
        patch_size=14,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    config = tf.DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[16, 16, 16, 16],
        fusion_hidden_size=16,
        head_hidden_size=8,
        depth_estimation_type=kind,
        max_depth=80,
    )
    tf.DepthAnythingForDepthEstimation(config).save_pretrained(folder)
    tf.DPTImageProcessorPil(
        size={"height": 56, "width": 56}, keep_aspect_ratio=True, ensure_multiple_of=14
    ).save_pretrained(folder)
    return folder
