"""Tiny random-weight GroundingDINO and SAM 2 video models saved as from_pretrained folders.

They run the real transformers code paths (processors, sessions, post-processing) offline;
their detections are garbage, which the tests allow for. Sizes follow shared notes/models.md.
"""

from __future__ import annotations

from pathlib import Path

WORDS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "red", "green", "blue", "cube", "black", "bowl", "a", "the"]


def save_tiny_grounding_dino(path: Path, seed: int = 0) -> Path:
    import torch
    from transformers import BertTokenizer, GroundingDinoConfig, GroundingDinoForObjectDetection, GroundingDinoImageProcessor, GroundingDinoProcessor

    torch.manual_seed(seed)
    tok = BertTokenizer(vocab={w: i for i, w in enumerate(WORDS)})  # vocab_file= would be ignored offline
    cfg = GroundingDinoConfig(
        backbone_config=dict(model_type="swin", embed_dim=16, depths=[1] * 4, num_heads=[1] * 4, window_size=4,
                             out_features=["stage2", "stage3", "stage4"], out_indices=[2, 3, 4]),
        text_config=dict(model_type="bert", vocab_size=len(WORDS), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=64, max_position_embeddings=64),
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=64, decoder_ffn_dim=64, encoder_attention_heads=2,
        decoder_attention_heads=2, num_queries=10, num_feature_levels=4, encoder_n_points=2, decoder_n_points=2, max_text_len=32,
    )
    GroundingDinoForObjectDetection(cfg).eval().save_pretrained(path)
    GroundingDinoProcessor(image_processor=GroundingDinoImageProcessor(size={"shortest_edge": 128, "longest_edge": 160}), tokenizer=tok).save_pretrained(path)
    return Path(path)


def save_tiny_sam2_video(path: Path, seed: int = 0, size: int = 128) -> Path:
    import torch
    from transformers import Sam2ImageProcessor, Sam2VideoConfig, Sam2VideoModel, Sam2VideoProcessor, Sam2VideoVideoProcessor

    torch.manual_seed(seed)
    s = size
    vision = dict(
        backbone_config=dict(model_type="sam2_hiera_det_model", hidden_size=16, num_attention_heads=1, embed_dim_per_stage=[16, 32, 64, 128],
                             num_attention_heads_per_stage=[1, 1, 1, 1], blocks_per_stage=[1, 1, 2, 1], window_size_per_stage=[4, 4, 4, 4],
                             global_attention_blocks=[3], window_positional_embedding_background_size=[2, 2], image_size=[s, s]),
        backbone_channel_list=[128, 64, 32, 16], backbone_feature_sizes=[[s // 4] * 2, [s // 8] * 2, [s // 16] * 2], fpn_hidden_size=128,
    )
    cfg = Sam2VideoConfig(
        vision_config=vision, prompt_encoder_config=dict(hidden_size=128, image_size=s, patch_size=16),
        mask_decoder_config=dict(hidden_size=128, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32), image_size=s,
        memory_attention_hidden_size=128, memory_attention_num_layers=1, memory_attention_feed_forward_hidden_size=64,
        memory_attention_rope_feat_sizes=[s // 16, s // 16], memory_encoder_hidden_size=128, mask_downsampler_embed_dim=128,
        memory_fuser_embed_dim=128, memory_fuser_intermediate_dim=64, memory_fuser_num_layers=1,
    )
    Sam2VideoModel(cfg).eval().save_pretrained(path)
    size_d = {"height": s, "width": s}
    Sam2VideoProcessor(image_processor=Sam2ImageProcessor(size=size_d), video_processor=Sam2VideoVideoProcessor(size=size_d)).save_pretrained(path)
    return Path(path)


def save_tiny_sam3_video(path: Path, seed: int = 0, size: int = 112, max_num_objects: int | None = None) -> Path:
    """Tiny SAM 3 video (detector + tracker) with thresholds at 0 so random weights yield objects.
    ``max_num_objects`` caps the objects tracked at once (random weights detect every query on
    every frame, and each tracked object costs a tracker pass per frame)."""
    import torch
    from transformers import CLIPTokenizer, Sam2VideoVideoProcessor, Sam3ImageProcessor, Sam3VideoConfig, Sam3VideoModel, Sam3VideoProcessor

    torch.manual_seed(seed)
    s, h = size, 128  # the detector's fpn_hidden_size must equal the tracker's hidden size (> 64)
    vit = dict(model_type="sam3_vit_model", hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, image_size=s,
               patch_size=14, window_size=4, global_attn_indexes=[1], pretrain_image_size=56)
    vision = dict(model_type="sam3_vision_model", backbone_config=vit, fpn_hidden_size=h, backbone_feature_sizes=[[4 * (s // 14)] * 2, [2 * (s // 14)] * 2, [s // 14] * 2])
    chars = "abcdefghijklmnopqrstuvwxyz"
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in chars:
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    merges = [("r", "e"), ("c", "u"), ("cu", "b"), ("cub", "e</w>")]  # tuples, not strings
    for a, b in merges:
        vocab[a + b] = len(vocab)
    det = dict(
        vision_config=vision,
        text_config=dict(model_type="clip_text_model", vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=32, projection_dim=h, bos_token_id=0, eos_token_id=1, pad_token_id=1),
        geometry_encoder_config=dict(hidden_size=h, num_layers=1, num_attention_heads=2, intermediate_size=64),
        detr_encoder_config=dict(hidden_size=h, num_layers=1, num_attention_heads=2, intermediate_size=64),
        detr_decoder_config=dict(hidden_size=h, num_layers=1, num_queries=8, num_attention_heads=2, intermediate_size=64),
        mask_decoder_config=dict(hidden_size=h, num_attention_heads=2),
    )
    trk = dict(
        vision_config=vision, prompt_encoder_config=dict(hidden_size=h, image_size=s, patch_size=14),
        mask_decoder_config=dict(hidden_size=h, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32), image_size=s,
        memory_attention_hidden_size=h, memory_attention_num_layers=1, memory_attention_feed_forward_hidden_size=64,
        memory_attention_rope_feat_sizes=[s // 14, s // 14], memory_encoder_hidden_size=h, mask_downsampler_embed_dim=h,
        memory_fuser_embed_dim=h, memory_fuser_intermediate_dim=64, memory_fuser_num_layers=1,
    )
    cfg = Sam3VideoConfig(detector_config=det, tracker_config=trk, low_res_mask_size=32, score_threshold_detection=0.0, new_det_thresh=0.0,
                          **({"max_num_objects": max_num_objects} if max_num_objects is not None else {}))
    Sam3VideoModel(cfg).eval().save_pretrained(path)
    tok = CLIPTokenizer(vocab=vocab, merges=merges, unk_token="<|endoftext|>", bos_token="<|startoftext|>", eos_token="<|endoftext|>", pad_token="<|endoftext|>")
    size_d = {"height": s, "width": s}
    Sam3VideoProcessor(image_processor=Sam3ImageProcessor(size=size_d), video_processor=Sam2VideoVideoProcessor(size=size_d), tokenizer=tok).save_pretrained(path)
    return Path(path)
