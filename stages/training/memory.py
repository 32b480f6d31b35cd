"""Cross-batch memory (Wang et al., "Cross-Batch Memory for Embedding Learning", CVPR 2020) for InfoNCE.

A first-in-first-out store of the camera and depth descriptors of the last ``size`` training places,
with their positions. Each step's queries are scored against it as well as against the batch, so a
batch of 32 sees ~1000 negatives for the cost of one matrix product: the places a descriptor confuses
with a query (look-alike streets across town) are then among its negatives far more often than in a
random batch of 32. Entries are a few steps stale (no gradient flows into them); the memory is emptied
when the head changes (end of the warm-up), and saved in the checkpoint so ``--resume`` continues exactly.
"""
from __future__ import annotations

import numpy as np
import torch


class DescriptorMemory:
    """FIFO of (camera descriptor, depth descriptor, position) triples, ``size`` rows at most."""

    def __init__(self, size: int, dim: int, device: str = "cpu"):
        self.size = int(size)
        self.rgb = torch.zeros((self.size, dim), dtype=torch.float32, device=device)
        self.depth = torch.zeros((self.size, dim), dtype=torch.float32, device=device)
        self.pos_m = np.zeros((self.size, 3), np.float64)
        self.count = 0  # rows filled
        self.head = 0  # next row to overwrite

    def clear(self) -> None:
        """Forget every entry (the descriptors came from a head that no longer exists)."""
        self.count = 0
        self.head = 0

    def view(self) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """The filled rows: (camera (n, D), depth (n, D), positions (n, 3))."""
        n = self.count
        return self.rgb[:n], self.depth[:n], self.pos_m[:n]

    def push(self, rgb: torch.Tensor, depth: torch.Tensor, pos_m: np.ndarray) -> None:
        """Append a batch (detached), overwriting the oldest rows once full."""
        b = min(len(rgb), self.size)
        rows = (self.head + np.arange(b)) % self.size
        idx = torch.from_numpy(rows).to(self.rgb.device)
        self.rgb[idx] = rgb[-b:].detach().float()
        self.depth[idx] = depth[-b:].detach().float()
        self.pos_m[rows] = np.asarray(pos_m)[-b:]
        self.head = int((self.head + b) % self.size)
        self.count = min(self.size, self.count + b)

    def state_dict(self) -> dict:
        """Tensors and counters for the checkpoint (only the filled rows)."""
        n = self.count
        return {"rgb": self.rgb[:n].cpu(), "depth": self.depth[:n].cpu(), "pos_m": torch.from_numpy(self.pos_m[:n].copy()),
                "head": self.head, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict()``'s output (a memory of another size starts empty)."""
        self.clear()
        if not state or int(state.get("size", -1)) != self.size:
            return
        n = len(state["rgb"])
        self.rgb[:n] = state["rgb"].to(self.rgb.device)
        self.depth[:n] = state["depth"].to(self.depth.device)
        self.pos_m[:n] = state["pos_m"].numpy()
        self.count = n
        self.head = int(state["head"])
