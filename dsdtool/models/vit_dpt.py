"""`dsdtool train-mde --arch vit-dpt`: a small ViT + DPT depth network (extra ``dsdtool[hf]``).

Built as the transformers implementation of Depth Anything: a DINOv2 backbone, the DPT neck
(reassemble + fusion) and Depth Anything's head. Sizes (:data:`VIT_DPT`): patch 8, width 96,
4 blocks of 3 heads, the four blocks' tokens (after the final layernorm) read by the neck and
reassembled at 4, 2, 1 and 1/2 times the patch grid, neck 32/48/64/96 channels, fusion 32,
head 16: about 1 M parameters, so that an epoch of the demo's synthetic world trains in well
under a minute on 2 CPU cores. Random initialisation (no pretrained weights, as for the ResNet).
``depth_estimation_type="metric"``: the head's sigmoid times ``max_depth``, so
``predicted_depth`` is depth in metres. The position embeddings (a square grid as wide as the
larger side) are interpolated to each input, as DINOv2 does.

Output folder: the model's own ``save_pretrained`` (``config.json`` + ``model.safetensors``) and
``preprocessor_config.json`` (ImageNet mean/std, the training size, LANCZOS resize), which
:func:`dsdtool.models.loader.load_mde` reads as family ``transformers`` with output kind
``metric_depth``: its ``predict(x)`` equals ``ViTDPT(x)["depth"]``.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dsdtool.core.outputs import atomic_write_bytes, atomic_write_text
from dsdtool.models.hf_depth import require_transformers
from dsdtool.models.mde import IMAGENET_MEAN, IMAGENET_STD
from dsdtool.models.monodepth2 import CONFIG_FILE

# The architecture: small enough for 2 CPU cores, the shape of Depth Anything's.
VIT_DPT = {"hidden": 96, "blocks": 4, "heads": 3, "mlp_ratio": 4, "neck": (32, 48, 64, 96),
           "fusion": 32, "head": 16}
PREPROCESSOR_FILE = "preprocessor_config.json"
PIL_LANCZOS = 1  # PIL.Image.Resampling.LANCZOS: how dsdtool resizes every network's input


class ViTDPT(nn.Module):
    """(B, 3, H, W) RGB in [0, 1] -> {"depth": (B, 1, H, W) metres}; ImageNet-normalised inside.

    ``model`` is the ``DepthAnythingForDepthEstimation`` that ``save_pretrained`` writes; the
    normalisation is the one the loaded folder's wrapper applies (the same float32 operations).
    """

    def __init__(self, model):
        super().__init__()
        self.model = model
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        depth = self.model(pixel_values=(x - self.mean) / self.std).predicted_depth
        return {"depth": depth[:, None]}


def build_vit_dpt(*, height: int, width: int, patch: int, max_depth: float) -> ViTDPT:
    """A randomly initialised ViT + DPT (draws from torch's global RNG: seed it first)."""
    transformers = require_transformers("--arch vit-dpt")
    a = VIT_DPT
    backbone = transformers.Dinov2Config(
        image_size=max(height, width), patch_size=patch, hidden_size=a["hidden"], num_hidden_layers=a["blocks"],
        num_attention_heads=a["heads"], mlp_ratio=a["mlp_ratio"], out_indices=list(range(1, a["blocks"] + 1)),
        reshape_hidden_states=False, apply_layernorm=True)
    config = transformers.DepthAnythingConfig(
        backbone_config=backbone, patch_size=patch, reassemble_hidden_size=a["hidden"],
        neck_hidden_sizes=list(a["neck"]), fusion_hidden_size=a["fusion"], head_hidden_size=a["head"],
        depth_estimation_type="metric", max_depth=int(max_depth))
    return freeze_unreached(ViTDPT(transformers.DepthAnythingForDepthEstimation(config)))


def freeze_unreached(net: ViTDPT) -> ViTDPT:
    """``net`` with the parameters its forward never reaches frozen (no gradient), so that
    DistributedDataParallel waits for none: DINOv2's ``mask_token`` (masked-image pre-training
    only) and the first fusion layer's residual unit (the first layer has no residual input)."""
    net.model.backbone.embeddings.mask_token.requires_grad_(False)
    net.model.neck.fusion_stage.layers[0].residual_layer1.requires_grad_(False)
    return net


def init_vit_depth_prior(net: ViTDPT, depth_m: float, max_depth: float) -> None:
    """Set the head's last bias so the untrained network predicts about ``depth_m`` everywhere
    (the ResNet's :func:`~dsdtool.models.train_mde.init_depth_prior` for the sigmoid x max_depth head)."""
    p = float(np.clip(depth_m / max_depth, 1e-4, 1 - 1e-4))
    with torch.no_grad():
        net.model.head.conv3.bias.fill_(math.log(p / (1 - p)))


def preprocessor_config(height: int, width: int, patch: int) -> dict:
    """What a DPT image processor needs to feed the model as dsdtool trained it."""
    return {"image_processor_type": "DPTImageProcessor", "do_resize": True,
            "size": {"height": height, "width": width}, "keep_aspect_ratio": False,
            "ensure_multiple_of": patch, "resample": PIL_LANCZOS, "do_rescale": True,
            "rescale_factor": 1 / 255, "do_normalize": True, "image_mean": list(IMAGENET_MEAN),
            "image_std": list(IMAGENET_STD), "do_pad": False}


def save_vit_dpt(net: ViTDPT, folder, *, height: int, width: int, patch: int, config: dict) -> Path:
    """``save_pretrained`` of the model, ``preprocessor_config.json`` and ``mde_config.json``
    (``config``, JSON-ready) into ``folder``; every file replaced atomically. Returns the folder."""
    folder = Path(folder)
    hf_logging = require_transformers("--arch vit-dpt").utils.logging
    bars = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()  # the CLI draws its own progress
    try:
        with tempfile.TemporaryDirectory(dir=folder, prefix=".save_pretrained.") as tmp:
            net.model.save_pretrained(tmp)
            for path in sorted(Path(tmp).iterdir()):  # config.json, model.safetensors
                atomic_write_bytes(folder / path.name, path.read_bytes())
    finally:
        if bars:
            hf_logging.enable_progress_bar()
    atomic_write_text(folder / PREPROCESSOR_FILE, json.dumps(preprocessor_config(height, width, patch), indent=2) + "\n")
    atomic_write_text(folder / CONFIG_FILE, json.dumps(config, indent=2, sort_keys=True) + "\n")
    return folder
