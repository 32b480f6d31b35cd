"""Config layer: named presets, a TOML file form and ``--set section.key=value`` overrides.

Order of precedence: preset < TOML file (``--config FILE``) < ``--set`` overrides < explicit CLI flags.
"""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterable

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import click

from schemas.config import FovConfig, ModalinkConfig, ModelConfig, TrainConfig, apply_mapping
from schemas.errors import ConfigError


def _paper() -> ModalinkConfig:
    return ModalinkConfig(preset="paper")


def _tiny() -> ModalinkConfig:
    # Same structure as the paper (ResNet trunk to layer3 -> NMF -> 2 NetVLADs), narrower and smaller
    # input, so it trains in minutes on 2 CPU cores.
    return ModalinkConfig(
        preset="tiny",
        fov=FovConfig(out_width=320, out_height=64),
        model=ModelConfig(
            preset="tiny", width=16, blocks=(1, 1, 1), input_width=320, input_height=64,
            nmf_components=16, nmf_iterations=8, netvlad_clusters=16,
            # From scratch (no ImageNet weights) per-modality BatchNorm closes the camera/depth gap faster:
            # synthetic shards, 150 steps: recall@1 0.175 -> 0.675 with it, -> 0.325 without.
            modality_bn=True,
            # The warm-up's GeM-pooled head stays in the descriptor at half the paper part's length: the
            # demo's data, four models (30-70 epochs), --prior none, per image on the drive in the mapped
            # direction +4.2 to +7.2 points (random walk smoothed -1.5 to +16.5, reversed smoothed -7.7 to +0.6).
            pooled_weight=0.5,
        ),
        # In-batch InfoNCE with a trunk warm-up (first 20 % of the budget, stages/training/warmup.py), camera
        # photometric jitter and pair mirroring: on the simulated town, 5 minutes of this (fp32) reached
        # revisit recall@1 0.36 where the lazy triplet stayed at chance (see README, Status).
        # Negatives beyond the 10 m recall threshold, so near-identical views 5-10 m apart are not pushed
        # apart; positives within 3 m and 35 degrees of view (another drive's view of the same place).
        train=TrainConfig(epochs=100, max_minutes=5.0, batch_size=32, loss="infonce", temperature=0.07,
                          positive_radius_m=3.0, positive_max_angle_deg=35.0, negative_radius_m=10.0,
                          lr=1e-3, lr_step_epochs=100, warmup_fraction=0.2, aux_weight=1.0,
                          augment_flip=0.5, augment_photometric=1.0, augment_shadow=0.6, augment_prob=0.0,
                          # facades in sun / shade (50 epochs, same seed: drive-1 recall@1 per image 0.382 -> 0.458)
                          augment_relight=0.6,
                          val_every_epochs=10,  # each validation encodes every keyframe: ~0.2 epoch of the budget
                          # bf16 trunk where the CPU has AMX/AVX512-BF16: 1.9x the steps in the same 5 minutes,
                          # revisit recall@1 0.36 -> 0.44 (same data, same seed)
                          precision="auto"),
    )


PRESETS = {"paper": _paper, "tiny": _tiny}


def preset(name: str) -> ModalinkConfig:
    """The config of a named preset."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}") from None


def load_toml(path: Path) -> dict[str, Any]:
    """Read a TOML config file into a dict."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc}); fix the file or pass --set overrides instead") from None
    except UnicodeDecodeError as exc:  # a binary or damaged file: TOML is UTF-8 text
        raise ConfigError(f"{path}: invalid TOML (not UTF-8 text: byte {exc.start}); give a TOML config file or "
                          "pass --set overrides instead") from None


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``["train.epochs=3", "fov.out_width=400"]`` -> nested dict (values parsed as TOML scalars)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. --set train.epochs=3")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # bare strings need no quotes
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def build_config(preset_name: str | None = None, toml_path: Path | None = None, overrides: Iterable[str] = ()) -> ModalinkConfig:
    """Compose preset, TOML file and overrides into one validated config."""
    file_values = load_toml(toml_path) if toml_path else {}
    name = preset_name or file_values.pop("preset", None) or "paper"
    file_values.pop("preset", None)
    cfg = preset(name)
    if file_values:
        cfg = apply_mapping(cfg, file_values, str(toml_path))
    over = parse_overrides(overrides)
    if over:
        cfg = apply_mapping(cfg, over, "--set")
    return cfg


def dump_toml(cfg: ModalinkConfig) -> str:
    """The config as TOML text (what `modalink config` prints and manifests embed as a dict)."""
    import tomli_w

    return tomli_w.dumps(cfg.to_dict())


# --- shared click options -------------------------------------------------------------------------

def workspace_option(f):
    """``--workspace DIR`` (env MODALINK_WORKSPACE, default ./modalink-workspace)."""
    return click.option("--workspace", "-w", "workspace", type=click.Path(file_okay=False), default=None,
                        help="Workspace folder (default: $MODALINK_WORKSPACE or ./modalink-workspace).")(f)


def config_options(f):
    """``--preset``, ``--config FILE`` and repeatable ``--set KEY=VALUE``."""
    f = click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                     help="Override one config value, e.g. --set train.epochs=3 (repeatable).")(f)
    f = click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
                     help="TOML config file (see `modalink config`).")(f)
    f = click.option("--preset", type=click.Choice(sorted(PRESETS)), default=None,
                     help="Named preset (default: paper, or the file's `preset`).")(f)
    return f


def config_from_options(preset_name: str | None, config_path: Path | None, overrides: Iterable[str]) -> ModalinkConfig:
    """Build the config from the standard options."""
    return build_config(preset_name, config_path, overrides)


def with_section(cfg: ModalinkConfig, section: str, **values: Any) -> ModalinkConfig:
    """Return ``cfg`` with explicit CLI flag values (None = not given) applied to one section."""
    given = {k: v for k, v in values.items() if v is not None}
    if not given:
        return cfg
    return replace(cfg, **{section: replace(getattr(cfg, section), **given)})
