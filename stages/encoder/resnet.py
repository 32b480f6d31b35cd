"""ResNet34 trunk in plain torch, cut after ``layer3`` (stride 16), with torchvision's state_dict keys.

The module and attribute names (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0``, ...)
match ``torchvision.models.resnet34`` so an ImageNet weights file loads with a strict key match for the
kept layers (``layer4`` and ``fc`` are dropped). ``width`` scales every stage (64 = ResNet34) and
``blocks`` sets the BasicBlocks per stage ((3, 4, 6) = ResNet34) for narrower presets.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import nn

from schemas.errors import InputError


class ModalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm with a second set of statistics/affine for depth images (``.depth``); conv weights stay shared.

    ``for_depth`` says which set the next batch goes through (a batch is all camera or all depth images).
    The camera set keeps torchvision's key names, so ImageNet weights still load into it.
    """

    def __init__(self, channels: int):
        super().__init__(channels)
        self.depth = nn.BatchNorm2d(channels)
        self.for_depth = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.depth(x) if self.for_depth else super().forward(x)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual (torchvision's BasicBlock layout)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, norm=nn.BatchNorm2d):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = norm(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = norm(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), norm(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetTrunk(nn.Module):
    """conv1 -> bn1 -> relu -> maxpool -> layer1..layer3; output ``4 * width`` channels at stride 16.

    The output ends in a ReLU, so the feature map is non-negative (what NMF needs).
    """

    def __init__(self, width: int = 64, blocks: Sequence[int] = (3, 4, 6), in_channels: int = 3,
                 modality_bn: bool = False):
        super().__init__()
        norm = ModalBatchNorm2d if modality_bn else nn.BatchNorm2d
        self.conv1 = nn.Conv2d(in_channels, width, 7, 2, 3, bias=False)
        self.bn1 = norm(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        chans = [width, width * 2, width * 4]
        in_ch = width
        for i, (n, ch) in enumerate(zip(blocks, chans)):
            stride = 1 if i == 0 else 2
            layer = [BasicBlock(in_ch, ch, stride, norm)] + [BasicBlock(ch, ch, 1, norm) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
            in_ch = ch
        self.out_channels = in_ch
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # Zero-init the last BN of each block: every block starts as identity (stable from scratch).
        for m in self.modules():
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)
                if isinstance(m.bn2, ModalBatchNorm2d):
                    nn.init.zeros_(m.bn2.depth.weight)

    def set_modality(self, depth: bool) -> None:
        """Route the next batch through the depth (True) or camera (False) BatchNorm sets."""
        for m in self.modules():
            if isinstance(m, ModalBatchNorm2d):
                m.for_depth = depth

    def stem(self, x: torch.Tensor) -> torch.Tensor:
        """conv1 -> bn1 -> relu -> maxpool (stride 4)."""
        return self.maxpool(self.relu(self.bn1(self.conv1(x))))

    def body(self, x: torch.Tensor) -> torch.Tensor:
        """layer1..layer3 on a stem output."""
        return self.layer3(self.layer2(self.layer1(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(self.stem(x))


def kept_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The entries of a torchvision resnet state_dict this trunk keeps (drops layer4.*, fc.*)."""
    return {k: v for k, v in state.items() if not k.startswith(("layer4.", "fc."))}


def load_backbone_weights(trunk: ResNetTrunk, path: Path) -> list[str]:
    """Load a torchvision ResNet34 state_dict file (``weights_only=True``) strictly into ``trunk``.

    Returns the ignored keys (layer4/fc). Raises InputError if the file is missing, not a state dict,
    or its keys/shapes do not match the trunk (e.g. a narrower preset).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"backbone weights {path} not found; pass a torchvision resnet34 state_dict file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise InputError(f"{path}: not a loadable weights file ({type(exc).__name__}); expected a resnet34 state_dict") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError(f"{path}: expected a state_dict (a dict of tensors), got {type(state).__name__}")
    kept = kept_keys(state)
    # With modality BatchNorm the depth sets ('.depth.') start as copies of the camera sets.
    own = {k: v for k, v in trunk.state_dict().items() if ".depth." not in k}
    missing = sorted(set(own) - set(kept))
    unexpected = sorted(set(kept) - set(own))
    bad = sorted(k for k in set(own) & set(kept) if tuple(own[k].shape) != tuple(kept[k].shape))
    if missing or unexpected or bad:
        first = (missing or unexpected or bad)[0]
        raise InputError(
            f"{path}: weights do not fit this backbone ({len(missing)} missing, {len(unexpected)} unexpected, "
            f"{len(bad)} wrong-shape keys, e.g. {first!r}); use a torchvision resnet34 file with the paper preset"
        )
    if len(own) != len(trunk.state_dict()):
        kept = dict(kept, **{k: kept[k.replace(".depth.", ".")] for k in trunk.state_dict() if ".depth." in k})
    trunk.load_state_dict(kept, strict=True)
    return sorted(set(state) - set(kept))
