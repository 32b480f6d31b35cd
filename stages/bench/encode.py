"""Encoder figures: encode images/s of a preset (eager fp32 vs faster variants, same run) and training images/s.

Run through ``modalink bench encode``. Weights are random (speed does not depend on them).
"""
from __future__ import annotations

import statistics
import time
from contextlib import nullcontext

import torch

from schemas.config import ModalinkConfig
from schemas.errors import ConfigError
from stages.encoder.api import cpu_has_bf16, mkldnn_bf16_available
from stages.encoder.model import RGB, ModaLinkNet
from stages.training.loss import lazy_triplet_loss


def _timed(fn, repeats: int) -> list[float]:
    fn()  # warm-up (allocations, oneDNN primitive creation)
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def _variant(net: ModaLinkNet, x: torch.Tensor, channels_last: bool, bf16: bool):
    xin = x.contiguous(memory_format=torch.channels_last) if channels_last else x

    def run():
        with torch.inference_mode():
            ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext()
            with ctx:
                feats = net.features(xin, RGB)
            return net.head(feats.float())

    return run


def bench_encode(preset: str = "paper", batch: int = 8, repeats: int = 5, quick: bool = False,
                 configs: dict[str, ModalinkConfig] | None = None, train: bool = True) -> dict:
    """Encode images/s of one preset (eager fp32, channels_last, bf16 where the CPU has it), same run, and
    training images/s of every preset in ``configs`` (name -> config; the CLI passes paper and tiny; default:
    the schema defaults, which are the paper preset). ``quick``: fewer repeats and training steps.

    Returns a dict of figures (median over ``repeats``) with each variant's descriptor difference against
    eager fp32 (max abs, on unit vectors), so a faster variant's accuracy cost is visible.
    """
    configs = configs or {"paper": ModalinkConfig(preset="paper")}
    if preset not in configs:
        raise ConfigError(f"bench encode: no config for preset {preset!r} (have {', '.join(configs)})")
    if quick:
        repeats, batch = min(repeats, 2), min(batch, 4)
    cfg = configs[preset]
    torch.manual_seed(0)
    mc = cfg.model
    net = ModaLinkNet(mc).eval()
    x = torch.randn(batch, 3, mc.input_height, mc.input_width)
    figures: dict = {"preset": cfg.preset, "input": f"{mc.input_width}x{mc.input_height}", "batch": batch,
                     "threads": torch.get_num_threads(), "descriptor_dim": mc.descriptor_dim, "encode": {}}
    variants = {"eager_fp32": (False, False), "channels_last_fp32": (True, False)}
    # measured wherever oneDNN runs bf16, emulated too: the figure shows what "auto" precision avoids
    figures["bf16_native"] = cpu_has_bf16()
    if mkldnn_bf16_available():
        variants["channels_last_bf16"] = (True, True)
    ref = None
    for name, (cl, bf) in variants.items():
        m = net.to(memory_format=torch.channels_last) if cl else net.to(memory_format=torch.contiguous_format)
        run = _variant(m, x, cl, bf)
        times = _timed(run, repeats)
        d = run().float()
        if ref is None:
            ref = d
        med = statistics.median(times)
        figures["encode"][name] = {"images_per_s": batch / med, "ms_per_image": 1000 * med / batch,
                                   "max_abs_diff_vs_fp32": float((d - ref).abs().max())}
    base = figures["encode"]["eager_fp32"]["images_per_s"]
    best = max(figures["encode"], key=lambda k: figures["encode"][k]["images_per_s"])
    figures["best"] = best
    figures["speedup_best_vs_eager"] = figures["encode"][best]["images_per_s"] / base
    net.to(memory_format=torch.contiguous_format)
    if train:
        figures["train"] = {}
        for name, c in configs.items():
            # The paper batch (8 queries x 12 images at 800x128) is slow on 2 cores: time 2 queries.
            q = 2 if c.model.input_width * c.model.input_height > 100_000 else None
            figures["train"][name] = bench_train(c, steps=1 if quick else 3, queries=q)
    return figures


def bench_train(cfg: ModalinkConfig, steps: int = 3, queries: int | None = None) -> dict:
    """Training images/s (forward + backward + Adam step) at the config's batch shape, NCHW (the top-level
    figures) and channels_last (what training uses on the CPU), same run, same weights and batch."""
    mc, tc = cfg.model, cfg.train
    B = queries or tc.batch_size
    n = B * (2 + tc.negatives)
    out: dict = {"images_per_step": n}
    for channels_last in (False, True):
        torch.manual_seed(0)
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        net = ModaLinkNet(mc).train().to(memory_format=fmt)
        opt = torch.optim.Adam(net.parameters(), lr=tc.lr)
        rgb = torch.randn(B, 3, mc.input_height, mc.input_width).contiguous(memory_format=fmt)
        depth = torch.randn(B * (1 + tc.negatives), 3 if mc.depth_input == "replicate3" else 1,
                            mc.input_height, mc.input_width).contiguous(memory_format=fmt)

        def step():
            d_rgb, d_depth = net.forward_pair(rgb, depth)
            loss = lazy_triplet_loss(d_rgb, d_depth[:B], d_depth[B:].reshape(B, tc.negatives, -1), tc.margin)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        med = statistics.median(_timed(step, steps))
        if channels_last:
            out["channels_last"] = {"s_per_step": med, "images_per_s": n / med}
            out["speedup_channels_last"] = out["s_per_step"] / med
        else:
            out.update(s_per_step=med, images_per_s=n / med)
    return out
