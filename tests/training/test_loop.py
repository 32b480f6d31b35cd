"""Training loop on synthetic shards: loss falls and recall rises; checkpoints resume exactly."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import preset
from schemas.errors import ConfigError
from stages.encoder.api import load_encoder, read_checkpoint
from stages.encoder.model import DEPTH, RGB
from stages.training.loop import Trainer, recall_at_1, split_validation
from synthetic import write_drives


# the paper's trainer (lazy triplet, mined negatives), on the tiny model
TRIPLET = dict(loss="lazy_triplet", warmup_fraction=0.0, max_minutes=0.0, positive_radius_m=5.0, positive_max_angle_deg=0.0,
               augment_flip=0.0, augment_photometric=0.0, augment_shadow=0.0, val_every_epochs=1, lr_step_epochs=8,
               precision="fp32")


def _cfg(epochs: int, **train):
    cfg = preset("tiny")
    # the pooled part of tiny's descriptor trains only under InfoNCE: the paper's trainer goes without it
    pooled = cfg.model.pooled_weight if train.get("loss") == "infonce" else 0.0
    return replace(cfg, model=replace(cfg.model, input_width=160, input_height=32, pooled_weight=pooled),
                   train=replace(cfg.train, **{**TRIPLET, **dict(epochs=epochs, batch_size=8, negatives=4, negative_radius_m=10.0,
                                                              augment_prob=0.0, lr=1e-3, val_fraction=0.0, num_threads=1), **train}))


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    # two drives through the same street, 2.5 m apart; facade colours vary little so the camera image's
    # brightness (fog) follows depth: a task a few hundred steps can learn
    p = write_drives(root, {"a": 0.0, "b": 2.5}, count=20, width=160, height=32, colour_spread=10.0)
    return p["a"] + p["b"]


def _recall(tr: Trainer) -> float:
    ids = np.arange(len(tr.store))
    P = tr.store.positions_m
    return recall_at_1(tr.encode(ids, RGB), P, tr.encode(ids, DEPTH), P, 5.0)


def test_short_training_lowers_loss_and_raises_recall(parts, tmp_path):
    torch.manual_seed(0)
    cfg = _cfg(30)
    cfg = replace(cfg, model=replace(cfg.model, modality_bn=True))
    tr = Trainer(parts, cfg, tmp_path / "m" / "model.pt")
    assert len(tr.train_idx) == 40 and tr.steps_per_epoch == 5
    before = _recall(tr)
    res = tr.run()
    after = _recall(tr)
    losses = [h["loss"] for h in res["history"]]
    # The 150-step run is chaotic: float rounding (AVX2 vs AVX-512) moves it as much as a new seed does.
    # Measured over train seeds 0-5 (1 thread): recall@1 (5 m) before 0.075-0.2, after 0.35-0.775,
    # a rise of 0.275-0.625; the margins below hold for all of them with room to spare.
    assert before < 0.25
    assert after >= before + 0.15
    assert np.mean(losses[-3:]) < np.mean(losses[:3]) - 0.02
    enc = load_encoder(tmp_path / "m" / "model.pt")
    assert enc.manifest["epoch"] == 30 and len(enc.manifest["metrics"]["history"]) == 30


def test_resume_continues_epochs_and_optimizer_state(parts, tmp_path):
    cfg = _cfg(2, cache_refresh_steps=3)
    full = Trainer(parts, cfg, tmp_path / "full" / "model.pt")
    full.run()
    half = Trainer(parts, cfg, tmp_path / "half" / "model.pt")
    half.run(epochs=1)
    ck1 = read_checkpoint(tmp_path / "half" / "model.pt")
    assert ck1["epoch"] == 1 and ck1["step"] == 5
    assert ck1["optimizer"]["state"][0]["step"].item() == 5
    resumed = Trainer(parts, cfg, tmp_path / "half" / "model.pt", resume=True)
    assert resumed.resumed and resumed.epoch == 1 and resumed.step == 5
    resumed.run()
    ck2 = read_checkpoint(tmp_path / "half" / "model.pt")
    ref = read_checkpoint(tmp_path / "full" / "model.pt")
    assert ck2["epoch"] == 2 and ck2["optimizer"]["state"][0]["step"].item() == 10
    assert ck2["scheduler"]["last_epoch"] == 2
    assert [h["epoch"] for h in ck2["metrics"]["history"]] == [1, 2]
    # an interrupted-and-resumed run ends where the uninterrupted one does
    for k, v in ref["state_dict"].items():
        assert torch.allclose(v.float(), ck2["state_dict"][k].float(), atol=1e-5), k
    with pytest.raises(ConfigError, match=r"--resume with a different model config"):
        other = replace(cfg, model=replace(cfg.model, netvlad_clusters=8))
        Trainer(parts, other, tmp_path / "half" / "model.pt", resume=True)


def test_validation_holds_out_runs_of_keyframes(parts):
    tr = Trainer(parts, _cfg(1, val_fraction=0.25, val_block=4), "/nonexistent/never-written.pt")
    train, val = split_validation(tr.store, 0.25, 4)
    # per drive of 20: runs of 4, every 4th run (offset 2) held out -> keyframes 8..11 of each drive
    assert sorted(tr.store.keyframe_index[val].tolist()) == [8, 8, 9, 9, 10, 10, 11, 11]
    assert len(train) == 32 and not set(train) & set(val)


def _infonce_cfg(epochs: int, **train):
    base = preset("tiny").train  # the tiny preset's own trainer: InfoNCE + warm-up, without its time budget
    return _cfg(epochs, **{**dict(loss="infonce", warmup_fraction=base.warmup_fraction, positive_radius_m=3.0,
                                  positive_max_angle_deg=35.0, augment_flip=0.5, augment_photometric=1.0,
                                  val_every_epochs=1, max_minutes=0.0), **train})


def test_infonce_with_warmup_reinitialises_the_head_and_raises_recall(parts, tmp_path):
    torch.manual_seed(0)
    # no photometric jitter here: in these synthetic streets the camera's brightness *is* the depth cue
    cfg = _infonce_cfg(30, augment_photometric=0.0, augment_flip=0.0)
    assert cfg.train.warmup_fraction == 0.2
    tr = Trainer(parts, cfg, tmp_path / "w" / "model.pt")
    before = _recall(tr)
    events = []
    res = tr.run(on_step=lambda s: events.append(s) if s.get("event") else None)
    after = _recall(tr)
    # warm-up over 20 % of the 150 steps, then one re-initialisation of NMF + NetVLADs on the warmed trunk
    assert [(e["event"], e["step"]) for e in events] == [("warmup_done", 30)]
    assert np.isnan(res["history"][0]["recall_at_1"])  # epochs of the warm-up are not validated
    # Chaotic like the run above. Measured over train seeds 0-5 (1 thread): recall@1 (5 m) before 0.075-0.2,
    # after 0.25-0.425 (a rise of 0.075-0.3); chance is about 0.15.
    assert before < 0.25
    assert after >= 0.2 and after >= before + 0.05
    ck = read_checkpoint(tmp_path / "w" / "model.pt")
    assert ck["warmup"]["done"] is True and "proj.weight" in ck["warmup"]["aux_state"]


def test_infonce_resume_inside_the_warmup_continues_exactly(parts, tmp_path):
    cfg = _infonce_cfg(4)  # warm-up = the first 4 of 20 steps: resumed after epoch 1 (5 steps), once done
    full = Trainer(parts, cfg, tmp_path / "full" / "model.pt")
    full.run()
    half = Trainer(parts, cfg, tmp_path / "half" / "model.pt")
    half.run(epochs=1)
    assert read_checkpoint(tmp_path / "half" / "model.pt")["warmup"]["done"] is True
    cfg6 = _infonce_cfg(4, warmup_fraction=0.35)  # 7 steps: the resume lands inside the warm-up
    a = Trainer(parts, cfg6, tmp_path / "a" / "model.pt")
    a.run()
    b = Trainer(parts, cfg6, tmp_path / "b" / "model.pt")
    b.run(epochs=1)
    assert read_checkpoint(tmp_path / "b" / "model.pt")["warmup"]["done"] is False
    b2 = Trainer(parts, cfg6, tmp_path / "b" / "model.pt", resume=True)
    assert not b2.warm_done
    b2.run()
    ref, got = read_checkpoint(tmp_path / "a" / "model.pt"), read_checkpoint(tmp_path / "b" / "model.pt")
    for k, v in ref["state_dict"].items():
        assert torch.allclose(v.float(), got["state_dict"][k].float(), atol=1e-5), k


def test_unknown_loss_is_a_config_error(parts):
    with pytest.raises(ConfigError, match=r"^config: train.loss: got 'contrastive', expected one of 'lazy_triplet', 'infonce'$"):
        Trainer(parts, _cfg(1, loss="contrastive"), "/nonexistent/never-written.pt")


def test_bf16_trunk_trains_and_its_checkpoint_encodes_in_fp32(parts, tmp_path):
    torch.manual_seed(0)
    tr = Trainer(parts, _infonce_cfg(2, precision="bf16", warmup_fraction=0.0), tmp_path / "b" / "model.pt")
    assert tr.bf16
    res = tr.run()
    assert all(np.isfinite(h["loss"]) and h["loss"] > 0 for h in res["history"])
    enc = load_encoder(tmp_path / "b" / "model.pt", precision="fp32")
    kf = tr.store.get(0)
    d = enc.encode_depth(kf.depth_m[None])
    assert d.shape == (1, enc.descriptor_dim) and abs(float(np.linalg.norm(d)) - 1.0) < 1e-5
    with pytest.raises(ConfigError, match=r"^config: train.precision: got 'fp16', expected one of 'fp32', 'bf16', 'auto'$"):
        Trainer(parts, _cfg(1, precision="fp16"), "/nonexistent/never-written.pt")


def test_cosine_schedule_after_the_warmup(parts):
    tr = Trainer(parts, _infonce_cfg(10, lr_schedule="cosine", lr=1e-3), "/nonexistent/never-written.pt")
    total = 10 * tr.steps_per_epoch  # 50 steps; warm-up 20 % = 10
    for step, want in ((0, 1e-3), (10, 1e-3), (30, 1e-3 * (0.02 + 0.49)), (50, 2e-5), (80, 2e-5)):
        tr.step = step
        assert tr.cosine_lr(total) == pytest.approx(want, rel=1e-9)
    with pytest.raises(ConfigError, match=r"^config: train.lr_schedule: got 'linear', expected one of 'step', 'cosine'$"):
        Trainer(parts, _cfg(1, lr_schedule="linear"), "/nonexistent/never-written.pt")


def test_time_budget_spans_resumes(parts, tmp_path):
    cfg = _infonce_cfg(500, max_minutes=0.05)  # 3 s of a 500-epoch schedule
    tr = Trainer(parts, cfg, tmp_path / "t" / "model.pt")
    step_s = []
    t0 = time.perf_counter()  # just before the trainer's own clock starts: these times are >= the trainer's
    res = tr.run(on_step=lambda s: step_s.append(time.perf_counter() - t0) if "loss" in s else None)
    assert 1 <= res["epochs"] < 500
    assert tr.budget_spent and tr.elapsed_s >= 3.0
    # the budget is checked after every step (and at each epoch's end): no step starts once it is spent,
    # so only the last step may end past it, on any CPU at any load (10 ms covers t0 -> the trainer's start)
    assert len(step_s) >= 2 and max(step_s[:-1]) <= 3.0 + 0.01
    again = Trainer(parts, cfg, tmp_path / "t" / "model.pt", resume=True)
    assert again.budget_spent and again.elapsed_s == pytest.approx(tr.elapsed_s)
    assert again.run()["epochs"] == res["epochs"]  # nothing more: a rerun of the demo does not train on


def _pooled(cfg, weight: float = 1.0):
    return replace(cfg, model=replace(cfg.model, pooled_weight=weight))


def test_pooled_head_is_the_networks_own_and_trains_through_its_term(parts, tmp_path):
    torch.manual_seed(0)
    tr = Trainer(parts, _pooled(_infonce_cfg(4)), tmp_path / "p" / "model.pt")
    assert tr.aux is tr.net.pooled
    # each parameter once in the optimiser (the pooled head is both the aux head and part of the net)
    opt_params = [p for g in tr.opt.param_groups for p in g["params"]]
    assert len(opt_params) == len({id(p) for p in opt_params}) == len(list(tr.net.parameters()))
    w0 = tr.net.pooled.proj.weight.detach().clone()
    tr.run()
    ck = read_checkpoint(tmp_path / "p" / "model.pt")
    assert ck["version"] == "2.0" and ck["model_config"]["pooled_weight"] == 1.0
    w1 = ck["state_dict"]["pooled.proj.weight"]
    assert (w1 - w0).abs().max() > 1e-4  # it trained
    assert torch.equal(ck["warmup"]["aux_state"]["proj.weight"], w1)
    enc = load_encoder(tmp_path / "p" / "model.pt")
    ids = np.arange(len(tr.store))
    rgb = np.stack([tr.store.get(i).rgb for i in ids])
    assert enc.descriptor_dim == 1280 + 256
    assert np.allclose(enc.encode_rgb(rgb), tr.encode(ids, RGB), atol=1e-5)


def test_pooled_descriptor_needs_the_infonce_trainer(parts):
    assert preset("tiny").model.pooled_weight == 0.5 and preset("paper").model.pooled_weight == 0
    with pytest.raises(ConfigError, match=r"model.pooled_weight > 0 needs train.loss = 'infonce'"):
        Trainer(parts, _pooled(_cfg(1)), "/nonexistent/never-written.pt")
