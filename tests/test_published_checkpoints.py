"""The published checkpoints' parameter names and shapes, written down from their architecture definitions, against
the networks that load them; a checkpoint that does not fit is refused in one line naming the keys.

SuperPoint: MagicLeap's SuperPointPretrainedNetwork `superpoint_v1.pth`. NetVLAD: the Pitts30k VGG16 checkpoints
(pytorch-NetVlad: `encoder.<i>` = VGG16 features up to conv5_3, `pool.conv` / `pool.centroids` for 64 clusters,
`WPCA.0` a 1x1 conv to 4096). LightGlue: cvg's `superpoint_lightglue.pth` (9 layers, `self_attn.<i>` /
`cross_attn.<i>` naming, 256-D). SAM: transformers' `facebook/sam-vit-base` (ViT-B/16 at 1024 px, windowed attention
with global blocks 2, 5, 8, 11, two-layer two-way mask decoder). GroundingDINO: transformers'
`IDEA-Research/grounding-dino-tiny` (Swin-T backbone, BERT-base text encoder, 6+6 deformable layers, 900 queries),
in the published checkpoint's key names (Swin's `attention.self.query`..., which transformers renames as it loads).
Depth Anything: transformers' `depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf` (DINOv2 ViT-S/14 at 518 px
read at blocks 3, 6, 9, 12, DPT neck of 48/96/192/384 channels fused at 64, metric head up to 80 m), with DINOv2's
`attention.attention.query` naming. The shapes are built on torch's meta device: nothing is allocated.
"""

from __future__ import annotations

import pytest
import torch

from spotter.errors import InputError
from spotter.vision.features import get_extractor
from spotter.vision.globaldesc import get_global
from spotter.vision.globaldesc.netvlad import netvlad_net
from spotter.vision.matching import get_matcher

SUPERPOINT_V1 = {
    "conv1a": (64, 1),
    "conv1b": (64, 64),
    "conv2a": (64, 64),
    "conv2b": (64, 64),
    "conv3a": (128, 64),
    "conv3b": (128, 128),
    "conv4a": (128, 128),
    "conv4b": (128, 128),
    "convPa": (256, 128),
    "convPb": (65, 256),
    "convDa": (256, 128),
    "convDb": (256, 256),
}
# VGG16 conv layers as indices of torchvision's `features` (ReLUs and pools between them), up to conv5_3
VGG16_CONVS = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128), 12: (256, 256), 14: (256, 256)}
VGG16_CONVS |= {17: (512, 256), 19: (512, 512), 21: (512, 512), 24: (512, 512), 26: (512, 512), 28: (512, 512)}


def superpoint_v1_shapes() -> dict[str, tuple[int, ...]]:
    out = {}
    for name, (cout, cin) in SUPERPOINT_V1.items():
        k = 1 if name in ("convPb", "convDb") else 3
        out[f"{name}.weight"], out[f"{name}.bias"] = (cout, cin, k, k), (cout,)
    return out


def netvlad_pitts30k_shapes(clusters: int = 64, pca_dim: int = 4096) -> dict[str, tuple[int, ...]]:
    out = {}
    for i, (cout, cin) in VGG16_CONVS.items():
        out[f"encoder.{i}.weight"], out[f"encoder.{i}.bias"] = (cout, cin, 3, 3), (cout,)
    out["pool.conv.weight"], out["pool.centroids"] = (clusters, 512, 1, 1), (clusters, 512)
    out["WPCA.0.weight"], out["WPCA.0.bias"] = (pca_dim, clusters * 512, 1, 1), (pca_dim,)
    return out


def lightglue_superpoint_shapes(layers: int = 9, d: int = 256) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {"posenc.Wr.weight": (d // 8, 2)}
    for i in range(layers):
        s, c = f"self_attn.{i}.", f"cross_attn.{i}."
        out |= {s + "Wqkv.weight": (3 * d, d), s + "Wqkv.bias": (3 * d,), s + "out_proj.weight": (d, d)}
        out |= {c + "to_qk.weight": (d, d), c + "to_v.weight": (d, d), c + "to_out.weight": (d, d)}
        for p in (s, c):
            out |= {p + "ffn.0.weight": (2 * d, 2 * d), p + "ffn.1.weight": (2 * d,), p + "ffn.3.weight": (d, 2 * d)}
        out |= {f"log_assignment.{i}.matchability.weight": (1, d), f"log_assignment.{i}.final_proj.weight": (d, d)}
        if i < layers - 1:
            out[f"token_confidence.{i}.token.0.weight"] = (1, d)
    return out


# the architecture values of the published config.json files (facebook/sam-vit-base, IDEA-Research/grounding-dino-tiny)
SAM_VIT_B = {
    "vision_config": {
        "hidden_size": 768,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "mlp_dim": 3072,
        "image_size": 1024,
        "patch_size": 16,
        "num_channels": 3,
        "output_channels": 256,
        "window_size": 14,
        "global_attn_indexes": [2, 5, 8, 11],
        "num_pos_feats": 128,
        "qkv_bias": True,
        "use_abs_pos": True,
        "use_rel_pos": True,
    },
    "prompt_encoder_config": {"hidden_size": 256, "image_size": 1024, "patch_size": 16, "mask_input_channels": 16},
    "mask_decoder_config": {
        "hidden_size": 256,
        "mlp_dim": 2048,
        "num_hidden_layers": 2,
        "num_attention_heads": 8,
        "attention_downsample_rate": 2,
        "num_multimask_outputs": 3,
        "iou_head_depth": 3,
        "iou_head_hidden_dim": 256,
    },
}
SWIN_T = {
    "embed_dim": 96,
    "depths": [2, 2, 6, 2],
    "num_heads": [3, 6, 12, 24],
    "window_size": 7,
    "image_size": 224,
    "patch_size": 4,
    "mlp_ratio": 4.0,
    "out_indices": [2, 3, 4],
}
BERT_BASE_UNCASED = {
    "vocab_size": 30522,
    "hidden_size": 768,
    "num_hidden_layers": 12,
    "num_attention_heads": 12,
    "intermediate_size": 3072,
    "max_position_embeddings": 512,
    "type_vocab_size": 2,
}
GROUNDING_DINO_TINY = {
    "d_model": 256,
    "encoder_layers": 6,
    "decoder_layers": 6,
    "encoder_ffn_dim": 2048,
    "decoder_ffn_dim": 2048,
    "encoder_attention_heads": 8,
    "decoder_attention_heads": 8,
    "num_queries": 900,
    "num_feature_levels": 4,
    "encoder_n_points": 4,
    "decoder_n_points": 4,
    "max_text_len": 256,
    "two_stage": True,
    "decoder_bbox_embed_share": True,
    "two_stage_bbox_embed_share": False,
    "query_dim": 4,
}


# depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf config.json: a DINOv2-small backbone (facebook/dinov2-small)
DINOV2_SMALL = {
    "hidden_size": 384,
    "num_hidden_layers": 12,
    "num_attention_heads": 6,
    "mlp_ratio": 4,
    "image_size": 518,
    "patch_size": 14,
    "out_indices": [3, 6, 9, 12],
    "apply_layernorm": True,
    "reshape_hidden_states": False,
}
DEPTH_ANYTHING_V2_METRIC_OUTDOOR_SMALL = {
    "reassemble_hidden_size": 384,
    "patch_size": 14,
    "reassemble_factors": [4, 2, 1, 0.5],
    "neck_hidden_sizes": [48, 96, 192, 384],
    "fusion_hidden_size": 64,
    "head_hidden_size": 32,
    "depth_estimation_type": "metric",
    "max_depth": 80,
}


def sam_vit_b_shapes() -> dict[str, tuple[int, ...]]:
    """Patch embedding, a windowed and two global encoder blocks, the neck, prompt encoder and mask decoder heads."""
    v, p, m = (SAM_VIT_B[k] for k in ("vision_config", "prompt_encoder_config", "mask_decoder_config"))
    d, grid, head = v["hidden_size"], v["image_size"] // v["patch_size"], v["hidden_size"] // v["num_attention_heads"]
    e, out = "vision_encoder.", v["output_channels"]
    shapes = {
        "shared_image_embedding.positional_embedding": (2, v["num_pos_feats"]),
        e + "patch_embed.projection.weight": (d, v["num_channels"], v["patch_size"], v["patch_size"]),
        e + "patch_embed.projection.bias": (d,),
        e + "pos_embed": (1, grid, grid, d),
        e + "neck.conv1.weight": (out, d, 1, 1),
        e + "neck.conv2.weight": (out, out, 3, 3),
        e + "neck.layer_norm2.weight": (out,),
    }
    for i in (0, 2, v["num_hidden_layers"] - 1):
        span = grid if i in v["global_attn_indexes"] else v["window_size"]
        b = f"{e}layers.{i}."
        shapes |= {b + "layer_norm1.weight": (d,), b + "attn.qkv.weight": (3 * d, d), b + "attn.proj.weight": (d, d)}
        shapes |= {b + "attn.rel_pos_h": (2 * span - 1, head), b + "attn.rel_pos_w": (2 * span - 1, head)}
        shapes |= {b + "mlp.lin1.weight": (v["mlp_dim"], d), b + "mlp.lin2.weight": (d, v["mlp_dim"])}
    c, q = p["hidden_size"], p["mask_input_channels"]
    shapes |= {
        "prompt_encoder.mask_embed.conv1.weight": (q // 4, 1, 2, 2),
        "prompt_encoder.mask_embed.conv2.weight": (q, q // 4, 2, 2),
        "prompt_encoder.mask_embed.conv3.weight": (c, q, 1, 1),
        "prompt_encoder.no_mask_embed.weight": (1, c),
        "prompt_encoder.not_a_point_embed.weight": (1, c),
    }
    shapes |= {f"prompt_encoder.point_embed.{i}.weight": (1, c) for i in range(4)}
    h, down, masks = (
        m["hidden_size"],
        m["hidden_size"] // m["attention_downsample_rate"],
        m["num_multimask_outputs"] + 1,
    )
    t = "mask_decoder.transformer."
    shapes |= {"mask_decoder.iou_token.weight": (1, h), "mask_decoder.mask_tokens.weight": (masks, h)}
    for i in range(m["num_hidden_layers"]):
        b = f"{t}layers.{i}."
        shapes |= {b + "self_attn.q_proj.weight": (h, h), b + "mlp.lin1.weight": (m["mlp_dim"], h)}
        for a in ("cross_attn_token_to_image", "cross_attn_image_to_token"):
            shapes |= {f"{b}{a}.q_proj.weight": (down, h), f"{b}{a}.out_proj.weight": (h, down)}
    shapes |= {t + "final_attn_token_to_image.q_proj.weight": (down, h), t + "layer_norm_final_attn.weight": (h,)}
    shapes |= {
        "mask_decoder.upscale_conv1.weight": (h, h // 4, 2, 2),
        "mask_decoder.upscale_conv2.weight": (h // 4, h // 8, 2, 2),
        "mask_decoder.upscale_layer_norm.weight": (h // 4,),
        "mask_decoder.iou_prediction_head.proj_in.weight": (m["iou_head_hidden_dim"], h),
        "mask_decoder.iou_prediction_head.proj_out.weight": (masks, m["iou_head_hidden_dim"]),
    }
    for i in range(masks):
        b = f"mask_decoder.output_hypernetworks_mlps.{i}."
        shapes |= {b + "proj_in.weight": (h, h), b + "proj_out.weight": (h // 8, h)}
    return shapes


def grounding_dino_tiny_shapes() -> dict[str, tuple[int, ...]]:
    """Swin-T patch embedding, the first block of every stage and the last block, the BERT embeddings and last layer,
    the projections into the 256-D model, the first and last encoder and decoder layers, and the box heads."""
    g, w, t = GROUNDING_DINO_TINY, SWIN_T, BERT_BASE_UNCASED
    d, e, sw = g["d_model"], w["embed_dim"], "model.backbone.conv_encoder.model."
    shapes = {
        sw + "embeddings.patch_embeddings.projection.weight": (e, 3, w["patch_size"], w["patch_size"]),
        sw + "embeddings.norm.weight": (e,),
    }
    for s, heads in enumerate(w["num_heads"]):
        c, fc = e * 2**s, int(e * 2**s * w["mlp_ratio"])
        for blk in {0, w["depths"][s] - 1} if s == len(w["depths"]) - 1 else {0}:
            b = f"{sw}encoder.layers.{s}.blocks.{blk}."
            shapes |= {f"{b}attention.self.{x}.weight": (c, c) for x in ("query", "key", "value")}
            shapes |= {b + "attention.output.dense.weight": (c, c), b + "layernorm_before.weight": (c,)}
            shapes |= {b + "attention.self.relative_position_bias_table": ((2 * w["window_size"] - 1) ** 2, heads)}
            shapes |= {b + "intermediate.dense.weight": (fc, c), b + "output.dense.weight": (c, fc)}
        if s < len(w["depths"]) - 1:
            shapes[f"{sw}encoder.layers.{s}.downsample.reduction.weight"] = (2 * c, 4 * c)
    levels = [e * 2 ** (i - 1) for i in w["out_indices"]]
    for i, c in enumerate(levels):
        shapes[f"{sw}hidden_states_norms.stage{w['out_indices'][i]}.weight"] = (c,)
        shapes[f"model.input_proj_vision.{i}.0.weight"] = (d, c, 1, 1)
    shapes[f"model.input_proj_vision.{len(levels)}.0.weight"] = (d, levels[-1], 3, 3)  # the extra, strided level
    tb, th = "model.text_backbone.", t["hidden_size"]
    shapes |= {
        tb + "embeddings.word_embeddings.weight": (t["vocab_size"], th),
        tb + "embeddings.position_embeddings.weight": (t["max_position_embeddings"], th),
        tb + "embeddings.token_type_embeddings.weight": (t["type_vocab_size"], th),
        f"{tb}encoder.layer.{t['num_hidden_layers'] - 1}.attention.self.query.weight": (th, th),
        f"{tb}encoder.layer.{t['num_hidden_layers'] - 1}.intermediate.dense.weight": (t["intermediate_size"], th),
        "model.text_projection.weight": (d, th),
        "model.level_embed": (g["num_feature_levels"], d),
        "model.query_position_embeddings.weight": (g["num_queries"], d),
    }
    for i in (0, g["encoder_layers"] - 1):
        b, heads = f"model.encoder.layers.{i}.", g["encoder_attention_heads"]
        samples = heads * g["num_feature_levels"] * g["encoder_n_points"]
        shapes |= {
            b + "deformable_layer.self_attn.sampling_offsets.weight": (2 * samples, d),
            b + "deformable_layer.self_attn.attention_weights.weight": (samples, d),
            b + "deformable_layer.fc1.weight": (g["encoder_ffn_dim"], d),
            b + "text_enhancer_layer.fc1.weight": (g["encoder_ffn_dim"] // 2, d),
            b + "fusion_layer.attn.vision_proj.weight": (g["encoder_ffn_dim"] // 2, d),
        }
    for i in (0, g["decoder_layers"] - 1):
        b, heads = f"model.decoder.layers.{i}.", g["decoder_attention_heads"]
        samples = heads * g["num_feature_levels"] * g["decoder_n_points"]
        shapes |= {
            b + "encoder_attn.sampling_offsets.weight": (2 * samples, d),
            b + "encoder_attn.attention_weights.weight": (samples, d),
            b + "encoder_attn_text.query.weight": (d, d),
            b + "fc1.weight": (g["decoder_ffn_dim"], d),
        }
    shapes |= {
        "model.decoder.reference_points_head.layers.0.weight": (d, g["query_dim"] // 2 * d),
        "model.enc_output.weight": (d, d),
        "model.encoder_output_bbox_embed.layers.2.weight": (4, d),
        "bbox_embed.0.layers.0.weight": (d, d),
        "bbox_embed.0.layers.2.weight": (4, d),
    }
    return shapes


def depth_anything_v2_small_shapes() -> dict[str, tuple[int, ...]]:
    """DINOv2 patch and position embeddings, the first and last blocks, the neck's reassemble, projection and fusion
    layers, and the depth head."""
    v, c = DINOV2_SMALL, DEPTH_ANYTHING_V2_METRIC_OUTDOOR_SMALL
    d, p = v["hidden_size"], v["patch_size"]
    grid, fc = v["image_size"] // p, v["mlp_ratio"] * d
    e = "backbone.embeddings."
    shapes = {
        e + "cls_token": (1, 1, d),
        e + "mask_token": (1, d),
        e + "position_embeddings": (1, grid * grid + 1, d),
        e + "patch_embeddings.projection.weight": (d, 3, p, p),
        e + "patch_embeddings.projection.bias": (d,),
        "backbone.layernorm.weight": (d,),
    }
    for i in (0, v["num_hidden_layers"] - 1):
        b = f"backbone.encoder.layer.{i}."
        shapes |= {f"{b}attention.attention.{x}.weight": (d, d) for x in ("query", "key", "value")}
        shapes |= {b + "attention.output.dense.weight": (d, d), b + "norm1.weight": (d,), b + "norm2.weight": (d,)}
        shapes |= {b + "layer_scale1.lambda1": (d,), b + "layer_scale2.lambda1": (d,)}
        shapes |= {b + "mlp.fc1.weight": (fc, d), b + "mlp.fc2.weight": (d, fc)}
    f, r = c["fusion_hidden_size"], "neck.reassemble_stage.layers."
    for i, (ch, factor) in enumerate(zip(c["neck_hidden_sizes"], c["reassemble_factors"], strict=True)):
        shapes[f"{r}{i}.projection.weight"] = (ch, c["reassemble_hidden_size"], 1, 1)
        if factor > 1:  # a transposed convolution up by the factor; 1 keeps the size, 0.5 a strided 3x3 convolution
            shapes[f"{r}{i}.resize.weight"] = (ch, ch, int(factor), int(factor))
        elif factor < 1:
            shapes[f"{r}{i}.resize.weight"] = (ch, ch, 3, 3)
        shapes[f"neck.convs.{i}.weight"] = (f, ch, 3, 3)
        b = f"neck.fusion_stage.layers.{i}."
        shapes[b + "projection.weight"] = (f, f, 1, 1)
        shapes |= {f"{b}residual_layer{j}.convolution{k}.weight": (f, f, 3, 3) for j in (1, 2) for k in (1, 2)}
    h = c["head_hidden_size"]
    shapes |= {"head.conv1.weight": (f // 2, f, 3, 3), "head.conv2.weight": (h, f // 2, 3, 3)}
    shapes |= {"head.conv3.weight": (1, h, 1, 1), "head.conv3.bias": (1,)}
    return shapes


def _published_layout(model) -> dict[str, tuple[int, ...]]:
    """The model's state dict under the names transformers writes a checkpoint with (and maps back as it loads)."""
    from transformers.core_model_loading import revert_weight_conversion

    return _shapes(revert_weight_conversion(model, model.state_dict()))


def _shapes(state) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in state.items()}


def test_superpoint_v1_layout_loads(tmp_path):
    from spotter.vision.features.superpoint import superpoint_net

    assert _shapes(superpoint_net().state_dict()) == superpoint_v1_shapes()
    path = tmp_path / "superpoint_v1.pth"
    torch.save({k: torch.randn(s) * 0.05 for k, s in superpoint_v1_shapes().items()}, path)
    assert get_extractor("superpoint", weights_path=str(path)).dim == 256


def test_netvlad_pitts30k_layout_loads(tmp_path):
    with torch.device("meta"):
        assert _shapes(netvlad_net(64, 4096).state_dict()) == netvlad_pitts30k_shapes()
    small = netvlad_pitts30k_shapes(clusters=4, pca_dim=16)
    path = tmp_path / "pitts30k_small.pth.tar"
    torch.save({"state_dict": {k: torch.randn(s) * 0.01 for k, s in small.items()}}, path)
    assert get_global("netvlad", weights_path=str(path)).dim == 16


def test_lightglue_superpoint_layout_loads(tmp_path):
    from kornia.feature import LightGlue

    preset = {k: v for k, v in LightGlue.features["superpoint"].items() if k != "weights"}
    with torch.device("meta"):
        own = _shapes(LightGlue(features=None, **preset).state_dict())
    published = lightglue_superpoint_shapes()
    renamed = {}
    for name, shape in published.items():
        part, i, rest = name.split(".", 2) if name.split(".")[0] in ("self_attn", "cross_attn") else (None, 0, name)
        renamed[f"transformers.{i}.{part}.{rest}" if part else name] = shape
    assert {k: own[k] for k in renamed} == renamed
    path = tmp_path / "superpoint_lightglue.pth"
    full = {k: torch.randn(s) * 0.02 for k, s in published.items()}
    # biases and norms of the layers above, which the table leaves out, with their kornia shapes
    for k, s in own.items():
        parts = k.split(".")
        name = ".".join([parts[2], parts[1], *parts[3:]]) if parts[0] == "transformers" else k
        if name not in full and k != "confidence_thresholds":
            full[name] = torch.randn(s) * 0.02
    torch.save(full, path)
    assert get_matcher("lightglue", "superpoint", weights_path=str(path)).features == "superpoint"


def test_a_checkpoint_that_does_not_fit_names_its_keys(tmp_path):
    state = {k: torch.zeros(s) for k, s in superpoint_v1_shapes().items()}
    state["conv1a.weight"] = torch.zeros(64, 3, 3, 3)  # an RGB first layer
    del state["convDb.bias"]
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "other.pth"
    torch.save(state, path)
    with pytest.raises(
        InputError,
        match=r"^.*other.pth is not a SuperPoint state dict: missing convDb.bias; unexpected extra.weight; "
        r"conv1a.weight is \(64, 3, 3, 3\), expected \(64, 1, 3, 3\)$",
    ):
        get_extractor("superpoint", weights_path=str(path))
    small = netvlad_pitts30k_shapes(clusters=4, pca_dim=16)
    del small["encoder.28.bias"]
    bad = tmp_path / "netvlad.pth"
    torch.save({k: torch.zeros(s) for k, s in small.items()}, bad)
    with pytest.raises(InputError, match=r"^.*netvlad.pth does not fit NetVLAD-VGG16: missing encoder.28.bias$"):
        get_global("netvlad", weights_path=str(bad))


def test_sam_vit_b_layout():
    import transformers as tf
    from transformers.models.sam.configuration_sam import SamMaskDecoderConfig, SamPromptEncoderConfig, SamVisionConfig

    config = tf.SamConfig(
        vision_config=SamVisionConfig(**SAM_VIT_B["vision_config"]),
        prompt_encoder_config=SamPromptEncoderConfig(**SAM_VIT_B["prompt_encoder_config"]),
        mask_decoder_config=SamMaskDecoderConfig(**SAM_VIT_B["mask_decoder_config"]),
    )
    with torch.device("meta"):
        own = _published_layout(tf.SamModel(config))
    pinned = sam_vit_b_shapes()
    assert {k: own.get(k) for k in pinned} == pinned
    assert sum(k.startswith("vision_encoder.layers.") and k.endswith(".attn.qkv.weight") for k in own) == 12


def test_grounding_dino_tiny_layout():
    import transformers as tf

    config = tf.GroundingDinoConfig(
        backbone_config=tf.SwinConfig(**SWIN_T), text_config=tf.BertConfig(**BERT_BASE_UNCASED), **GROUNDING_DINO_TINY
    )
    with torch.device("meta"):
        own = _published_layout(tf.GroundingDinoForObjectDetection(config))
    pinned = grounding_dino_tiny_shapes()
    assert {k: own.get(k) for k in pinned} == pinned
    assert not any(".attention.q_proj." in k for k in own)  # Swin in the published naming, not transformers' own


@pytest.mark.parametrize("kind", ["detector", "segmenter"])
def test_langsam_folders_in_the_published_naming_load_every_weight(tmp_path, kind):
    from safetensors.torch import load_file
    from transformers.core_model_loading import revert_weight_conversion

    from spotter.vision.grounded_sam import _load
    from tests.checkpoints import grounding_dino_folder, sam_folder

    folder = (grounding_dino_folder if kind == "detector" else sam_folder)(tmp_path / kind)
    written = load_file(folder / "model.safetensors")
    if kind == "detector":  # written as the published checkpoint names Swin's weights
        assert any(k.endswith("blocks.0.attention.self.query.weight") for k in written)
    model, _ = _load(kind, str(folder))
    loaded = revert_weight_conversion(model, model.state_dict())
    assert set(written) <= set(loaded)
    assert all(torch.equal(loaded[k], v) for k, v in written.items())  # every weight as written, none re-initialised


@pytest.mark.parametrize(
    ("kind", "drop", "reshape"),
    [
        ("detector", "model.level_embed", "model.text_projection.weight"),
        ("segmenter", "mask_decoder.iou_token.weight", "vision_encoder.patch_embed.projection.weight"),
    ],
)
def test_langsam_weights_that_do_not_fit_name_their_keys(tmp_path, kind, drop, reshape):
    """transformers would re-initialise the missing and mis-shaped weights and carry on; the loader refuses."""
    from safetensors.torch import load_file, save_file

    from spotter.vision.grounded_sam import _load
    from tests.checkpoints import grounding_dino_folder, sam_folder

    folder = (grounding_dino_folder if kind == "detector" else sam_folder)(tmp_path / kind)
    state = load_file(folder / "model.safetensors")
    want = tuple(state[reshape].shape)
    del state[drop]
    state[reshape] = torch.zeros(*want, 2)
    state["extra.weight"] = torch.zeros(1)
    save_file(state, folder / "model.safetensors", metadata={"format": "pt"})
    name = "GroundingDinoForObjectDetection" if kind == "detector" else "SamModel"
    with pytest.raises(InputError) as err:
        _load(kind, str(folder))
    assert str(err.value) == (
        f"mask 'langsam': the weights in {folder} do not fit {name}: missing {drop}; unexpected extra.weight; "
        f"{reshape} is {(*want, 2)}, expected {want}"
    )


def test_depth_anything_v2_metric_outdoor_small_layout():
    import transformers as tf

    config = tf.DepthAnythingConfig(
        backbone_config=tf.Dinov2Config(**DINOV2_SMALL), **DEPTH_ANYTHING_V2_METRIC_OUTDOOR_SMALL
    )
    with torch.device("meta"):
        own = _published_layout(tf.DepthAnythingForDepthEstimation(config))
    pinned = depth_anything_v2_small_shapes()
    assert {k: own.get(k) for k in pinned} == pinned
    assert sum(k.endswith(".attention.attention.query.weight") for k in own) == 12
    assert "neck.reassemble_stage.layers.2.resize.weight" not in own  # factor 1: no resize layer


def test_a_depth_folder_in_the_published_naming_loads_every_weight(tmp_path):
    from safetensors.torch import load_file
    from transformers.core_model_loading import revert_weight_conversion

    from spotter.vision.lift.depth_model import _load
    from tests.checkpoints import depth_anything_folder

    folder = depth_anything_folder(tmp_path / "depth")
    written = load_file(folder / "model.safetensors")
    assert any(k.endswith("layer.0.attention.attention.query.weight") for k in written)  # DINOv2's published naming
    model, _ = _load(str(folder))
    loaded = revert_weight_conversion(model, model.state_dict())
    assert set(written) <= set(loaded)
    assert all(torch.equal(loaded[k], v) for k, v in written.items())


def test_depth_weights_that_do_not_fit_name_their_keys(tmp_path):
    """transformers would re-initialise the missing and mis-shaped weights and carry on; the depth loader refuses."""
    from safetensors.torch import load_file, save_file

    from spotter.vision.lift.depth_model import TransformersDepth
    from tests.checkpoints import depth_anything_folder

    folder = depth_anything_folder(tmp_path / "depth")
    state = load_file(folder / "model.safetensors")
    del state["head.conv3.weight"]
    state["neck.convs.0.weight"] = torch.zeros(16, 16, 5, 5)
    state["extra.weight"] = torch.zeros(1)
    save_file(state, folder / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(InputError) as err:
        TransformersDepth(folder)
    assert str(err.value) == (
        f"lift.depth_model: the weights in {folder} do not fit DepthAnythingForDepthEstimation: missing "
        "head.conv3.weight; unexpected extra.weight; neck.convs.0.weight is (16, 16, 5, 5), expected (16, 16, 3, 3)"
    )
