"""Which CPUs train and encode in bf16 under ``precision = "auto"``: only those with bf16 instructions.
oneDNN also offers bf16 on AVX-512 CPUs without them, emulated and slower than fp32."""
from __future__ import annotations

import pytest
import torch

from stages.encoder import api


@pytest.mark.parametrize("machine,onednn,avx512_bf16,amx,native", [
    ("x86_64", True, False, False, False),   # AVX-512 without bf16: oneDNN emulates it
    ("x86_64", True, True, False, True),     # AVX512-BF16 (Cooper Lake, Zen 4)
    ("x86_64", True, False, True, True),     # AMX (Sapphire Rapids)
    ("x86_64", False, False, False, False),  # AVX2 only: oneDNN has no bf16
    ("aarch64", True, False, False, True),   # Arm: oneDNN's answer is the BF16 extension itself
    ("aarch64", False, False, False, False),
])
def test_native_bf16_needs_the_instructions_not_only_onednn(monkeypatch, machine, onednn, avx512_bf16, amx, native):
    monkeypatch.setattr(api.platform, "machine", lambda: machine)
    monkeypatch.setattr(api, "mkldnn_bf16_available", lambda: onednn)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    assert api.cpu_has_bf16() is native


def test_auto_precision_encoder_follows_the_native_check(monkeypatch, tmp_path):
    from stages.encoder.model import ModaLinkNet
    from pipeline.config import preset

    cfg = preset("tiny")
    net = ModaLinkNet(cfg.model)
    for has, want in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(api, "cpu_has_bf16", lambda has=has: has)
        enc = api.Encoder(net, cfg.model, "0" * 64, {}, device="cpu", precision="auto")
        assert enc.precision == want
