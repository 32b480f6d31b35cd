"""The training loop: lazy triplet loss (paper eq. 4) with cached hard-negative mining, or in-batch
InfoNCE, an optional trunk warm-up (stages/training/warmup.py), validation recall@1 and atomic
checkpoints every epoch. Reports through callbacks; never prints.

Reproducibility: every epoch reseeds numpy and torch from ``(seed, epoch)`` and refreshes the mining cache
at its start, so a run resumed from an epoch checkpoint continues exactly as an uninterrupted run.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from schemas.config import ModalinkConfig, TrainConfig
from schemas.config_validation import revalidated
from schemas.errors import ConfigError, InputError, WorkspaceError
from stages.encoder.api import cpu_has_bf16, model_manifest, pick_device, read_checkpoint, wants_channels_last
from stages.io.atomic import sha256_file
from stages.encoder.model import DEPTH, RGB, ModaLinkNet, model_config_from_dict
from stages.encoder.preprocess import depth_to_input, rgb_to_input
from stages.encoder.resnet import load_backbone_weights
from stages.training.checkpointing import save_model, training_checkpoint
from stages.training.augment import augmented_camera_input, augmented_depth, flip_mask
from stages.training.dataset import KeyframeStore
from stages.training.kmeans import init_clusters
from stages.training.loss import info_nce_loss, lazy_triplet_loss
from stages.training.schedule import cosine_lr, warmup_over
from stages.training.warmup import PooledHead
from stages.training.mining import best_positive, negative_candidates, pick_negatives, place_neighbours
from stages.training.threads import auto_threads
from stages.training.validation import recall_at_1, split_validation
from stages.training.view_pairs import training_yaws, view_axes, view_positive_codes

__all__ = ["Trainer", "recall_at_1", "split_validation", "train_encoder"]

Callback = Callable[[dict], None]


class Trainer:
    """State of one training run (model, optimiser, data, mining cache)."""

    def __init__(self, parts: Sequence[Path], cfg: ModalinkConfig, out_path: Path, resume: bool = False,
                 backbone_weights: Path | None = None, shard_sets: list[dict] | None = None):
        self.cfg = cfg
        self.tc: TrainConfig = cfg.train
        self.mc = cfg.model
        self.out_path = Path(out_path)
        self.shard_sets = shard_sets or []
        # configs built in code (replace(...)) skip the loader: check them against the field types here
        revalidated(self.tc, "train")
        revalidated(self.mc, "model")
        if self.tc.view_positives and (self.tc.loss != "infonce" or self.tc.positive_max_angle_deg <= 0):
            raise ConfigError("train.view_positives needs train.loss = 'infonce' and train.positive_max_angle_deg > 0 "
                              "(a view is a positive only when it looks the camera's way); use --preset tiny or set both")
        if self.mc.pooled_weight > 0 and self.tc.loss != "infonce":
            raise ConfigError("model.pooled_weight > 0 needs train.loss = 'infonce' (the pooled head trains through "
                              "its own InfoNCE term); use --preset tiny or set model.pooled_weight = 0")
        if not 0.0 <= self.tc.warmup_fraction < 1.0:
            raise ConfigError(f"train.warmup_fraction {self.tc.warmup_fraction}: must be in [0, 1)")
        self.threads = auto_threads(self.tc.num_threads)
        torch.set_num_threads(self.threads)
        self.device = pick_device(self.tc.device)
        yaws = training_yaws(cfg.map.view_yaws_deg) if self.tc.view_positives else (0.0,)
        self.store = KeyframeStore(parts, self.mc, cache_rows=self.tc.cache_rows, view_yaws_deg=yaws, fov=cfg.fov,
                                   need_cloud=self.tc.augment_prob > 0)
        self.train_idx, self.val_idx = split_validation(self.store, self.tc.val_fraction, self.tc.val_block)
        if len(self.train_idx) < 2:
            raise WorkspaceError(f"only {len(self.train_idx)} training keyframes; ingest more or longer drives to train")
        self._plan_pairs(yaws)
        self.epoch = 0
        self.step = 0
        self.history: list[dict] = []
        torch.manual_seed(self.tc.seed)
        self.net = ModaLinkNet(self.mc)
        resumed = resume and self.out_path.is_file()
        self.manifest_behind = False  # resumed from a checkpoint saved after its manifest: rewrite them together
        if resumed:
            ckpt = read_checkpoint(self.out_path)
            # the checkpoint its manifest describes (or one a stopped run saved after it): never a damaged one
            seen = model_manifest(self.out_path, ckpt, sha256_file(self.out_path), resuming=True)
            self.manifest_behind = bool(seen.get("manifest_behind"))
            if model_config_from_dict(ckpt["model_config"]) != self.mc:
                raise ConfigError(f"{self.out_path}: --resume with a different model config; use the same preset/overrides or a new --name")
            self.net.load_state_dict(ckpt["state_dict"])
        elif backbone_weights is not None:
            load_backbone_weights(self.net.backbone, backbone_weights)
            if self.net.depth_conv1 is not None:
                with torch.no_grad():
                    self.net.depth_conv1.weight.copy_(self.net.backbone.conv1.weight.sum(dim=1, keepdim=True))
        # auxiliary pooled head: trains the trunk first (warm-up), then stays as a second loss; with
        # model.pooled_weight > 0 it is the network's own pooled head (part of the descriptor)
        if self.net.pooled is not None:
            self.aux = self.net.pooled
        else:
            self.aux = PooledHead(self.net.backbone.out_channels) if self.tc.warmup_fraction > 0 else None
        self.warm_done = self.aux is None
        self.train_s = 0.0  # optimiser time so far (warm-up end under a time budget)
        self.elapsed_s = 0.0  # wall time of all runs so far (the max_minutes budget spans resumes)
        self.net.to(self.device)
        fast = self.device == "cuda" or cpu_has_bf16()
        self.bf16 = self.tc.precision == "bf16" or (self.tc.precision == "auto" and fast)
        self.channels_last = wants_channels_last(self.device, self.bf16)
        if self.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        own_aux = self.aux is not None and self.aux is not self.net.pooled
        params = list(self.net.parameters()) + (list(self.aux.parameters()) if own_aux else [])
        self.opt = torch.optim.Adam(params, lr=self.tc.lr, weight_decay=self.tc.weight_decay)
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, step_size=max(1, self.tc.lr_step_epochs), gamma=self.tc.lr_gamma)
        self.init_info: dict = {}
        if resumed:
            self._restore(ckpt)
        else:
            self._init_clusters()
        self.resumed = resumed
        self.cache_rgb: np.ndarray | None = None
        self.cache_depth: np.ndarray | None = None

    def _plan_pairs(self, yaws: tuple[float, ...]) -> None:
        """Each training keyframe's positives (real views, and turned views when ``yaws`` has more than the
        real one) and negative candidates, from the keyframes' positions and view directions."""
        tc = self.tc
        pos = self.store.positions_m[self.train_idx]
        self.positives, self.near = place_neighbours(pos, tc.positive_radius_m, tc.negative_radius_m)
        if tc.positive_max_angle_deg > 0:
            # a place seen from the opposite lane or at a crossing from another street is not a positive
            views = self.store.view_dirs[self.train_idx]
            cos_min = math.cos(math.radians(tc.positive_max_angle_deg))
            self.positives = [p[(views[p] @ views[i]) >= cos_min] for i, p in enumerate(self.positives)]
        # InfoNCE positives as codes j * len(yaws) + view (train-local j); None: real views only
        self.view_codes = None
        if len(yaws) > 1:
            g = self.train_idx
            axes = view_axes(self.store.T_world_cam[g], self.store.T_cam_lidar[g], yaws)
            self.view_codes = view_positive_codes(pos, axes, tc.positive_radius_m, tc.positive_max_angle_deg,
                                                  tc.view_positive_radius_m)
        self.neg_candidates = [negative_candidates(len(pos), n) for n in self.near]
        if all(len(c) == 0 for c in self.neg_candidates):
            raise WorkspaceError(f"no keyframe lies beyond {tc.negative_radius_m} m of another: drives too short to mine negatives")

    def _restore(self, ckpt: dict) -> None:
        """Optimiser, schedule, counters, history and warm-up state of the checkpoint being resumed."""
        self.opt.load_state_dict(ckpt["optimizer"])
        self.sched.load_state_dict(ckpt["scheduler"])
        self.epoch = int(ckpt["epoch"])
        self.step = int(ckpt.get("step", 0))
        self.history = list(ckpt.get("metrics", {}).get("history", []))
        warm = ckpt.get("warmup") or {}
        if self.aux is not None and warm.get("aux_state"):
            self.aux.load_state_dict(warm["aux_state"])
        self.warm_done = bool(warm.get("done", self.aux is None))
        self.train_s = float(warm.get("train_s", 0.0))
        self.elapsed_s = float(warm.get("elapsed_s", 0.0))

    @property
    def compute(self) -> str:
        """How the trunk runs: precision, memory layout and (CPU) threads."""
        parts = ["bf16" if self.bf16 else "fp32"] + (["channels_last"] if self.channels_last else [])
        if self.device == "cpu":
            parts.append(f"{self.threads} thread{'s' if self.threads != 1 else ''}")
        return ", ".join(parts)

    @property
    def budget_spent(self) -> bool:
        """The ``max_minutes`` budget is used up (by this run and the runs it resumes)."""
        return self.tc.max_minutes > 0 and self.elapsed_s >= self.tc.max_minutes * 60

    @property
    def steps_per_epoch(self) -> int:
        """Optimiser steps in one epoch (every training keyframe is a query once)."""
        return math.ceil(len(self.train_idx) / max(1, min(self.tc.batch_size, len(self.train_idx))))

    # --- data ---------------------------------------------------------------------------------------
    def _raw_rgb(self, ids: Sequence[int]) -> np.ndarray:
        """(B, h, w, 3) uint8 camera images of keyframes ``ids`` at the model input size."""
        return np.stack([self.store.get(i).rgb for i in ids])

    def _rgb_batch(self, ids: Sequence[int]) -> torch.Tensor:
        return torch.from_numpy(rgb_to_input(self._raw_rgb(ids), self.mc)).to(self.device)

    def _depth_batch(self, ids: Sequence[int], rng: np.random.Generator | None = None,
                     flip: np.ndarray | None = None, views: Sequence[int] | None = None) -> torch.Tensor:
        """Network input of the depth images of keyframes ``ids`` (re-projected from a perturbed cloud with
        probability ``augment_prob`` when ``rng`` is given; mirrored where ``flip`` is True). ``views``: per
        id, the index of the store's view yaw (0 = the real view; others are the rendered virtual views)."""
        depths = []
        for n, i in enumerate(ids):
            kf = self.store.get(i)
            d = None
            if views is not None and views[n] > 0:
                depths.append(kf.view_depth_m[views[n] - 1])
                continue
            if rng is not None and self.tc.augment_prob > 0 and rng.random() < self.tc.augment_prob:
                d = augmented_depth(kf.cloud_xyz, kf.T_cam_lidar, kf.K, self.mc.input_width, self.mc.input_height, rng,
                                    self.tc.augment_rotation_deg, self.tc.augment_shift_m, self.cfg.fov, kf.scale)
            depths.append(kf.depth_m if d is None else d)
        depths = np.stack(depths)
        if flip is not None:
            depths[flip] = depths[flip, :, ::-1]
        return torch.from_numpy(depth_to_input(depths, self.mc)).to(self.device)

    @torch.no_grad()
    def _init_clusters(self) -> None:
        rng = np.random.default_rng([self.tc.seed, 7])
        ids = rng.choice(self.train_idx, size=min(self.tc.init_samples, len(self.train_idx)), replace=False)
        self.init_info = init_clusters(self.net, self._layout(self._rgb_batch(ids)), self._layout(self._depth_batch(ids)),
                                       seed=self.tc.seed)

    @torch.no_grad()
    def encode(self, ids: Sequence[int], modality: str, batch: int = 32) -> np.ndarray:
        """Descriptors of keyframes ``ids`` (eval mode, no augmentation)."""
        self.net.eval()
        out = []
        for s in range(0, len(ids), batch):
            chunk = ids[s:s + batch]
            x = self._rgb_batch(chunk) if modality == RGB else self._depth_batch(chunk)
            out.append(self.net(self._layout(x), modality).float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.net.descriptor_dim), np.float32)

    def refresh_cache(self) -> None:
        """Re-encode all training keyframes (both modalities) for mining."""
        self.cache_rgb = self.encode(self.train_idx, RGB)
        self.cache_depth = self.encode(self.train_idx, DEPTH)

    def validate(self) -> float:
        """recall@1 within ``val_threshold_m``: held-out camera images against the depth of all keyframes."""
        if len(self.val_idx) == 0:
            return float("nan")
        all_idx = np.arange(len(self.store))
        q = self.encode(self.val_idx, RGB)
        db = self.encode(all_idx, DEPTH)
        return recall_at_1(q, self.store.positions_m[self.val_idx], db, self.store.positions_m, self.tc.val_threshold_m)

    # --- one step -----------------------------------------------------------------------------------
    def train_step(self, local_q: np.ndarray, rng: np.random.Generator) -> float:
        """One optimiser step on the queries ``local_q`` (indices into train_idx)."""
        tc = self.tc
        pos_ids, neg_ids = [], []
        for q in local_q:
            if tc.positive_choice == "descriptor" and self.cache_rgb is not None:
                p = best_positive(self.cache_rgb[q], self.cache_depth, self.positives[q])
            else:
                p = int(q)  # nearest in space: the keyframe's own depth image (0 m)
            pos_ids.append(p)
            neg_ids.append(pick_negatives(rng, None if self.cache_rgb is None else self.cache_rgb[q], self.cache_depth,
                                          self.neg_candidates[q], tc.negatives, tc.hard_fraction))
        g = self.train_idx
        rgb = self._rgb_batch(g[local_q])
        depth = self._depth_batch(g[np.concatenate([np.asarray(pos_ids)] + neg_ids)], rng)
        self.net.train()
        d = self.net.paper_head(self._features_pair(rgb, depth))
        B = len(local_q)
        d_rgb, d_depth = d[:B], d[B:]
        loss = lazy_triplet_loss(d_rgb, d_depth[:B], d_depth[B:].reshape(B, tc.negatives, -1), tc.margin)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        return float(loss.item())

    def _warmup_over(self, total_steps: int) -> bool:
        return warmup_over(self.tc, self.train_s, self.step, total_steps)

    def cosine_lr(self, total_steps: int) -> float:
        """The cosine schedule's lr now (stages/training/schedule.py)."""
        return cosine_lr(self.tc, self.train_s, self.step, total_steps)

    def end_warmup(self) -> dict:
        """Re-initialise NMF and both NetVLADs by k-means on the warmed trunk (see warmup.py)."""
        self._init_clusters()
        self.warm_done = True
        return self.init_info

    def _layout(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` in the trunk's memory format (channels_last where ``wants_channels_last``)."""
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def _features_pair(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Trunk features of a (camera, depth) batch; the trunk under bf16 autocast when ``self.bf16``."""
        rgb, depth = self._layout(rgb), self._layout(depth)
        if not self.bf16:
            return self.net.features_pair(rgb, depth)
        with torch.autocast(self.device, dtype=torch.bfloat16):
            return self.net.features_pair(rgb, depth).float()

    def _positive_of(self, q: int, rng: np.random.Generator) -> int:
        cands = self.positives[q]
        return int(cands[rng.integers(len(cands))]) if len(cands) else int(q)

    def train_step_infonce(self, local_q: np.ndarray, rng: np.random.Generator) -> float:
        """One step of in-batch InfoNCE (through the auxiliary head only while warming up)."""
        tc = self.tc
        B = len(local_q)
        views = None
        if self.view_codes is not None:
            n_views = len(self.store.view_yaws_deg)
            codes = np.array([self.view_codes[int(q)][rng.integers(len(self.view_codes[int(q)]))] for q in local_q])
            pos, views = codes // n_views, codes % n_views
        else:
            pos = np.array([self._positive_of(int(q), rng) for q in local_q])
        g = self.train_idx
        # mirrored pairs (the same mirrored place seen by both sensors): a new training place for free
        flip = flip_mask(rng, B, tc.augment_flip)
        raw = self._raw_rgb(g[local_q])
        raw[flip] = raw[flip, :, ::-1]
        rgb = augmented_camera_input(raw, rng, tc.augment_photometric, tc.augment_shadow, tc.augment_relight).to(self.device)
        depth = self._depth_batch(g[pos], rng, flip=flip, views=views)
        P = self.store.positions_m
        dist = np.linalg.norm(P[g[local_q]][:, None] - P[g[pos]][None], axis=2)
        same = torch.from_numpy(dist <= tc.negative_radius_m).to(self.device)
        self.net.train()
        feats = self._features_pair(rgb, depth)
        loss = torch.zeros((), device=self.device)
        if self.warm_done:
            # the paper's descriptor and the pooled head each get their own InfoNCE term (below), so the
            # two parts of a pooled descriptor are each trained to match alone
            d = self.net.paper_head(feats)
            loss = info_nce_loss(d[:B], d[B:], same, tc.temperature)
        if self.aux is not None:
            a = self.aux(feats)
            w = 1.0 if not self.warm_done else tc.aux_weight
            loss = loss + w * info_nce_loss(a[:B], a[B:], same, tc.temperature)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        return float(loss.item())

    # --- checkpoint ---------------------------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """The checkpoint dict (schemas/model.py) of the current state."""
        return training_checkpoint(self)

    def save(self) -> str:
        """Write model.pt and manifest.json (both atomic); returns the checkpoint sha256."""
        self.manifest_behind = False
        return save_model(self.out_path, self.checkpoint(), int(self.net.descriptor_dim),
                          {"train": int(len(self.train_idx)), "val": int(len(self.val_idx))})

    # --- the run ------------------------------------------------------------------------------------
    def run(self, epochs: int | None = None, on_step: Callback | None = None, on_epoch: Callback | None = None) -> dict:
        """Train until ``epochs`` epochs are done in total (or the time budget ends); returns a summary."""
        tc = self.tc
        total_epochs = tc.epochs if epochs is None else epochs
        B = max(1, min(tc.batch_size, len(self.train_idx)))
        steps_per_epoch = self.steps_per_epoch
        infonce = tc.loss == "infonce"
        mining = not infonce and (tc.hard_fraction > 0 or tc.positive_choice == "descriptor")
        t_start = time.perf_counter()
        elapsed_before = self.elapsed_s
        stop = False
        while self.epoch < total_epochs and not stop and not self.budget_spent:
            rng = np.random.default_rng([tc.seed, self.epoch])
            torch.manual_seed(tc.seed * 100003 + self.epoch)
            order = rng.permutation(len(self.train_idx))
            losses, images, t_epoch = [], 0, time.perf_counter()
            for s in range(steps_per_epoch):
                if not self.warm_done and self._warmup_over(tc.epochs * steps_per_epoch):  # the config's schedule, not this call's
                    info = self.end_warmup()
                    if on_step:
                        on_step({"epoch": self.epoch, "step": self.step, "event": "warmup_done", "init": info,
                                 "steps_per_epoch": steps_per_epoch})
                if tc.lr_schedule == "cosine" and self.warm_done:
                    lr_now = self.cosine_lr(tc.epochs * steps_per_epoch)
                    for group in self.opt.param_groups:
                        group["lr"] = lr_now
                if mining and tc.cache_refresh_steps > 0 and s % tc.cache_refresh_steps == 0:
                    self.refresh_cache()
                local_q = order[s * B:(s + 1) * B]
                if len(local_q) == 0:
                    break
                t0 = time.perf_counter()
                if infonce or not self.warm_done:
                    loss = self.train_step_infonce(local_q, rng)
                    n_img = 2 * len(local_q)
                else:
                    loss = self.train_step(local_q, rng)
                    n_img = len(local_q) * (2 + tc.negatives)
                self.train_s += time.perf_counter() - t0
                images += n_img
                losses.append(loss)
                if on_step:
                    on_step({"epoch": self.epoch, "step": self.step, "loss": loss,
                             "images_per_s": n_img / max(time.perf_counter() - t0, 1e-9),
                             "steps_per_epoch": steps_per_epoch})
                if tc.max_minutes > 0 and elapsed_before + time.perf_counter() - t_start > tc.max_minutes * 60:
                    stop = True
                    break
            train_s = time.perf_counter() - t_epoch
            self.sched.step()
            self.epoch += 1
            last = stop or self.epoch >= total_epochs
            due = self.warm_done and (last or self.epoch % max(1, tc.val_every_epochs) == 0)
            recall = self.validate() if due else float("nan")
            record = {"epoch": self.epoch, "loss": float(np.mean(losses)) if losses else float("nan"),
                      "recall_at_1": recall, "images_per_s": images / max(train_s, 1e-9),
                      "train_s": train_s, "lr": float(self.opt.param_groups[0]["lr"]), "stopped_early": stop}
            self.history.append(record)
            self.elapsed_s = elapsed_before + time.perf_counter() - t_start  # checkpoints included
            checksum = self.save()
            if on_epoch:
                on_epoch(dict(record, checksum=checksum, path=str(self.out_path)))
        return {"epochs": self.epoch, "history": self.history, "path": str(self.out_path),
                "train_keyframes": int(len(self.train_idx)), "val_keyframes": int(len(self.val_idx)),
                "resumed": self.resumed, "seconds": time.perf_counter() - t_start}


def train_encoder(parts: Sequence[Path], cfg: ModalinkConfig, out_path: Path, *, resume: bool = False,
                  backbone_weights: Path | None = None, shard_sets: list[dict] | None = None,
                  on_step: Callback | None = None, on_epoch: Callback | None = None) -> dict:
    """Train (or resume) an encoder on shard ``parts``; writes ``out_path`` + manifest.json every epoch."""
    if not parts:
        raise InputError("no shard parts to train on; run `modalink ingest` first")
    trainer = Trainer(parts, cfg, out_path, resume=resume, backbone_weights=backbone_weights, shard_sets=shard_sets)
    return trainer.run(on_step=on_step, on_epoch=on_epoch)
