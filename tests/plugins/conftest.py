"""Tiny randomly initialised models of the real architectures, saved into a temporary folder (no downloads)."""

from __future__ import annotations

import pytest


def byte_vocab() -> dict[str, int]:
    """A byte-level CLIP vocabulary without merges: every byte character, each also with ``</w>``, + specials."""
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    chars = list(bytes_to_unicode().values())
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return vocab


def tiny_clip_text(hidden: int = 32, max_pos: int = 77):
    """(tokenizer, text model) of a tiny CLIP."""
    import torch
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    vocab = byte_vocab()
    tok = CLIPTokenizer(vocab=vocab, merges=[], model_max_length=max_pos)
    torch.manual_seed(0)
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=max_pos,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"])
    return tok, CLIPTextModel(cfg).eval()


@pytest.fixture(scope="session")
def tiny_clip_dir(tmp_path_factory):
    """A tiny CLIP text model + tokenizer saved with ``save_pretrained``."""
    d = tmp_path_factory.mktemp("clip")
    tok, model = tiny_clip_text()
    tok.save_pretrained(d)
    model.save_pretrained(d)
    return d


@pytest.fixture(scope="session")
def tiny_depth_anything_dir(tmp_path_factory):
    """A tiny Depth Anything (DINOv2 backbone, hidden 32, patch 14, image 70) + its DPT image processor."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    d = tmp_path_factory.mktemp("depth_anything")
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            patch_size=14, image_size=70, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, neck_hidden_sizes=[16, 16, 16, 16], reassemble_hidden_size=32,
                              fusion_hidden_size=16, head_hidden_size=8, reassemble_factors=[4, 2, 1, 0.5])
    torch.manual_seed(0)
    DepthAnythingForDepthEstimation(cfg).eval().save_pretrained(d)
    proc = DPTImageProcessor(size={"height": 70, "width": 70}, keep_aspect_ratio=True, ensure_multiple_of=14)
    proc.save_pretrained(d)
    return d


@pytest.fixture(scope="session")
def tiny_dinov2_dir(tmp_path_factory):
    """A tiny DINOv2 (hidden 32, patch 14)."""
    import torch
    from transformers import Dinov2Config, Dinov2Model

    d = tmp_path_factory.mktemp("dinov2")
    torch.manual_seed(0)
    Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                             patch_size=14, image_size=56)).eval().save_pretrained(d)
    return d


@pytest.fixture(scope="session")
def tiny_sd_inpaint_dir(tmp_path_factory):
    """A tiny Stable Diffusion inpainting pipeline (9-channel UNet, tiny VAE, tiny CLIP text encoder + tokenizer)."""
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, StableDiffusionInpaintPipeline, UNet2DConditionModel

    d = tmp_path_factory.mktemp("sd_inpaint")
    torch.manual_seed(0)
    unet = UNet2DConditionModel(block_out_channels=(32, 64), layers_per_block=1, sample_size=8, in_channels=9,
                                out_channels=4, down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
                                up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"), cross_attention_dim=32,
                                norm_num_groups=16, attention_head_dim=8)
    vae = AutoencoderKL(block_out_channels=(16, 32), in_channels=3, out_channels=3, latent_channels=4,
                        down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"),
                        up_block_types=("UpDecoderBlock2D", "UpDecoderBlock2D"), norm_num_groups=16)
    tok, text = tiny_clip_text()
    sched = DDIMScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", clip_sample=False,
                          set_alpha_to_one=False, steps_offset=1)
    pipe = StableDiffusionInpaintPipeline(vae=vae, text_encoder=text, tokenizer=tok, unet=unet, scheduler=sched,
                                          safety_checker=None, feature_extractor=None, requires_safety_checker=False)
    pipe.save_pretrained(d)
    return d
