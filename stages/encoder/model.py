"""The ModaLink encoder: shared ResNet trunk (to layer3) -> NMF(K) -> two NetVLADs, concatenated.

One network encodes both modalities with shared weights (paper section III-B): a camera image and the
depth image of the same place should land close in descriptor space. The descriptor is
``[NetVLAD(features) ; NetVLAD(P)]`` L2-normalised, of length ``C*clusters + K*clusters``
(256*64 + 16*64 = 17408 for the paper preset). With ``model.pooled_weight = w > 0`` a GeM-pooled vector
of the same feature map (stages/encoder/pooled.py) is appended: ``[d_paper ; w * d_pooled]``, L2-normalised
again, ``pooled_dim`` longer.
"""
from __future__ import annotations

from dataclasses import asdict
from typing import Any

import torch
from torch import nn

from schemas.config import ModelConfig
from schemas.config_validation import validated
from stages.encoder.netvlad import NetVLAD
from stages.encoder.nmf import NMF
from stages.encoder.pooled import PooledHead
from stages.encoder.resnet import ResNetTrunk

RGB = "rgb"
DEPTH = "depth"


class ModaLinkNet(nn.Module):
    """Shared-weight cross-modal encoder. ``forward(x, modality)`` -> (B, descriptor_dim) unit vectors."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = ResNetTrunk(cfg.width, cfg.blocks, in_channels=3, modality_bn=cfg.modality_bn)
        # 'stem1': depth gets its own 1-channel first conv; everything after it is shared.
        self.depth_conv1 = nn.Conv2d(1, cfg.width, 7, 2, 3, bias=False) if cfg.depth_input == "stem1" else None
        if self.depth_conv1 is not None:
            with torch.no_grad():
                self.depth_conv1.weight.copy_(self.backbone.conv1.weight.sum(dim=1, keepdim=True))
        C = self.backbone.out_channels
        self.nmf = NMF(C, cfg.nmf_components, cfg.nmf_iterations)
        self.vlad_features = NetVLAD(C, cfg.netvlad_clusters)
        self.vlad_nmf = NetVLAD(cfg.nmf_components, cfg.netvlad_clusters)
        self.pooled = PooledHead(C, cfg.pooled_dim) if cfg.pooled_weight > 0 else None

    @property
    def descriptor_dim(self) -> int:
        return self.vlad_features.out_dim + self.vlad_nmf.out_dim + (self.cfg.pooled_dim if self.pooled is not None else 0)

    def features(self, x: torch.Tensor, modality: str) -> torch.Tensor:
        """Trunk feature map (B, C, H/16, W/16), non-negative."""
        bb = self.backbone
        if self.cfg.modality_bn:
            bb.set_modality(modality == DEPTH)
        if modality == DEPTH and self.depth_conv1 is not None:
            x = bb.maxpool(bb.relu(bb.bn1(self.depth_conv1(x))))
        else:
            x = bb.stem(x)
        return bb.body(x)

    def paper_head(self, feats: torch.Tensor) -> torch.Tensor:
        """NMF + both NetVLADs on a feature map (always fp32) -> the paper's unit descriptor."""
        feats = feats.float()
        P = self.nmf(feats)
        d = torch.cat([self.vlad_features(feats), self.vlad_nmf(P)], dim=1)
        return nn.functional.normalize(d, dim=1)

    def head(self, feats: torch.Tensor) -> torch.Tensor:
        """The unit descriptor of a feature map: the paper's, with the weighted pooled vector appended when
        ``model.pooled_weight > 0``."""
        d = self.paper_head(feats)
        if self.pooled is None:
            return d
        return nn.functional.normalize(torch.cat([d, self.cfg.pooled_weight * self.pooled(feats)], dim=1), dim=1)

    def forward_pair(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode camera and depth images in one pass through the shared body (one set of BatchNorm
        statistics over both modalities, the mix the running statistics then hold)."""
        d = self.head(self.features_pair(rgb, depth))
        return d[: len(rgb)], d[len(rgb):]

    def features_pair(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Trunk feature maps of ``cat([rgb, depth])`` (see ``forward_pair``).

        Fully shared BatchNorm needs one pass over both modalities (its statistics span the whole batch).
        With modality BatchNorm each modality has its own statistics anyway, so the two go through the trunk
        as two batches: the same result without splitting and re-joining the batch at every BatchNorm
        (slicing and concatenating the activations, forward and backward, took ~30 % of a CPU step).
        """
        if self.cfg.modality_bn:
            return torch.cat([self.features(rgb, RGB), self.features(depth, DEPTH)])
        bb = self.backbone
        if self.depth_conv1 is None:
            stem = bb.stem(torch.cat([rgb, depth]))
        else:
            stem = torch.cat([bb.stem(rgb), bb.maxpool(bb.relu(bb.bn1(self.depth_conv1(depth))))])
        return bb.body(stem)

    def forward(self, x: torch.Tensor, modality: str = RGB) -> torch.Tensor:
        return self.head(self.features(x, modality))


def config_to_dict(cfg: Any) -> dict:
    """A dataclass config as a plain dict (tuples -> lists) for checkpoints and manifests."""
    def plain(v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(asdict(cfg))


def model_config_from_dict(d: dict) -> ModelConfig:
    """Rebuild a ModelConfig from a checkpoint dict (unknown keys from newer minors are ignored)."""
    known = {f for f in ModelConfig.__dataclass_fields__}
    vals = {k: v for k, v in d.items() if k in known}
    return validated(ModelConfig, vals, "checkpoint model_config", "model.")
