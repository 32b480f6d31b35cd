"""Every numeric config value is range-checked at load: one ConfigError line naming the key and the value,
so `modalink config --set ...` and every command refuse it before any work starts."""
from __future__ import annotations

import pytest

from pipeline.config import PRESETS, build_config
from schemas.errors import ConfigError

# (override, the key the error names): NaN, inf, negative, zero where meaningless, counts < 1,
# probabilities outside [0, 1], min >= max pairs
BAD = [
    # source / keyframes
    ("source.sync_tolerance_ms=-1", "source.sync_tolerance_ms"),
    ("source.sync_tolerance_ms=nan", "source.sync_tolerance_ms"),
    ("source.gnss_sigma_m=0", "source.gnss_sigma_m"),
    ("source.gnss_sigma_m=inf", "source.gnss_sigma_m"),
    ("keyframes.spacing_m=0", "keyframes.spacing_m"),
    ("keyframes.spacing_m=nan", "keyframes.spacing_m"),
    # fov
    ("fov.lidar_max_elevation_deg=nan", "fov.lidar_max_elevation_deg"),
    ("fov.lidar_max_elevation_deg=95", "fov.lidar_max_elevation_deg"),
    ("fov.out_width=0", "fov.out_width"),
    ("fov.out_height=-4", "fov.out_height"),
    ("fov.completion_search_px=-1", "fov.completion_search_px"),
    ("fov.completion_sigma_m=-1", "fov.completion_sigma_m"),
    ("fov.max_depth_m=0", "fov.max_depth_m"),
    ("fov.max_depth_m=-5", "fov.max_depth_m"),
    ("fov.max_depth_m=inf", "fov.max_depth_m"),
    ("fov.max_depth_m=nan", "fov.max_depth_m"),
    ("fov.depth_scale_m=0", "fov.depth_scale_m"),
    # model
    ("model.width=0", "model.width"),
    ("model.blocks=[]", "model.blocks"),
    ("model.blocks=[1, 1]", "model.blocks"),
    ("model.blocks=[1, 1, 1, 1]", "model.blocks"),
    ("model.blocks=[1, 0, 1]", "model.blocks"),
    ("model.input_width=0", "model.input_width"),
    ("model.input_height=0", "model.input_height"),
    ("model.input_height=8", "model.input_height"),
    ("model.input_height=1000000", "model.input_height"),  # would exhaust memory before any message
    ("model.input_width=9000", "model.input_width"),
    ("model.width=4096", "model.width"),
    ("model.netvlad_clusters=100000", "model.netvlad_clusters"),
    ("fov.out_width=100000", "fov.out_width"),
    ("model.nmf_components=0", "model.nmf_components"),
    ("model.nmf_iterations=-1", "model.nmf_iterations"),
    ("model.netvlad_clusters=0", "model.netvlad_clusters"),
    ("model.depth_min_m=-1", "model.depth_min_m"),
    ("model.depth_max_m=0", "model.depth_max_m"),
    ("model.depth_max_m=inf", "model.depth_max_m"),
    ("model.depth_empty_value=nan", "model.depth_empty_value"),
    ("model.pooled_weight=inf", "model.pooled_weight"),
    ("model.pooled_dim=0", "model.pooled_dim"),
    # train
    ("train.lr=nan", "train.lr"),
    ("train.lr=-1", "train.lr"),
    ("train.lr=inf", "train.lr"),
    ("train.lr=0", "train.lr"),
    ("train.temperature=0", "train.temperature"),
    ("train.temperature=nan", "train.temperature"),
    ("train.batch_size=0", "train.batch_size"),
    ("train.epochs=0", "train.epochs"),
    ("train.epochs=-1", "train.epochs"),
    ("train.max_minutes=-1", "train.max_minutes"),
    ("train.max_minutes=nan", "train.max_minutes"),
    ("train.negatives=0", "train.negatives"),
    ("train.hard_fraction=1.5", "train.hard_fraction"),
    ("train.margin=-0.1", "train.margin"),
    ("train.positive_radius_m=0", "train.positive_radius_m"),
    ("train.negative_radius_m=2", "train.negative_radius_m"),  # below the paper's 5 m positive radius
    ("train.lr_step_epochs=0", "train.lr_step_epochs"),
    ("train.lr_gamma=0", "train.lr_gamma"),
    ("train.weight_decay=-1", "train.weight_decay"),
    ("train.cache_refresh_steps=-1", "train.cache_refresh_steps"),
    ("train.val_fraction=1", "train.val_fraction"),
    ("train.val_fraction=-0.1", "train.val_fraction"),
    ("train.val_threshold_m=0", "train.val_threshold_m"),
    ("train.augment_rotation_deg=-5", "train.augment_rotation_deg"),
    ("train.augment_shift_m=nan", "train.augment_shift_m"),
    ("train.seed=-1", "train.seed"),
    ("train.num_threads=-1", "train.num_threads"),
    ("train.augment_prob=2", "train.augment_prob"),
    ("train.cache_rows=0", "train.cache_rows"),
    ("train.init_samples=0", "train.init_samples"),
    ("train.val_block=0", "train.val_block"),
    ("train.val_every_epochs=0", "train.val_every_epochs"),
    ("train.positive_max_angle_deg=-1", "train.positive_max_angle_deg"),
    ("train.positive_max_angle_deg=200", "train.positive_max_angle_deg"),
    ("train.view_positive_radius_m=0", "train.view_positive_radius_m"),
    ("train.warmup_fraction=1", "train.warmup_fraction"),
    ("train.aux_weight=-1", "train.aux_weight"),
    ("train.augment_flip=-0.5", "train.augment_flip"),
    ("train.augment_photometric=-1", "train.augment_photometric"),
    ("train.augment_shadow=nan", "train.augment_shadow"),
    ("train.augment_relight=1.1", "train.augment_relight"),
    # map
    ("map.compact_dim=0", "map.compact_dim"),
    ("map.batch_size=0", "map.batch_size"),
    ("map.view_empty_warn_excess=-1", "map.view_empty_warn_excess"),
    # localize
    ("localize.top_k=0", "localize.top_k"),
    ("localize.every=0", "localize.every"),
    ("localize.keyframes_m=-1", "localize.keyframes_m"),
    ("localize.batch_size=0", "localize.batch_size"),
    ("localize.sequence_window=-2", "localize.sequence_window"),
    ("localize.sequence_window_keyframes=0", "localize.sequence_window_keyframes"),
    ("localize.sequence_typical_speed_mps=0", "localize.sequence_typical_speed_mps"),
    ("localize.sequence_max_view_empty=0", "localize.sequence_max_view_empty"),
    ("localize.sequence_max_view_empty=inf", "localize.sequence_max_view_empty"),
    ("localize.sequence_jump=-3", "localize.sequence_jump"),
    ("localize.sequence_jump=nan", "localize.sequence_jump"),
    ("localize.sequence_max_speed_mps=0", "localize.sequence_max_speed_mps"),
    ("localize.sequence_step_cost=-1", "localize.sequence_step_cost"),
    ("localize.sequence_search_k=0", "localize.sequence_search_k"),
    ("localize.sequence_speed_cost=inf", "localize.sequence_speed_cost"),
    ("localize.sequence_speed_window=-1", "localize.sequence_speed_window"),
    ("localize.sequence_link_radius_keyframes=inf", "localize.sequence_link_radius_keyframes"),
    ("localize.sequence_link_max_angle_deg=nan", "localize.sequence_link_max_angle_deg"),
    ("localize.sequence_link_cost=-1", "localize.sequence_link_cost"),
    ("localize.sequence_reverse_cost=nan", "localize.sequence_reverse_cost"),
    ("localize.sequence_view_share=2", "localize.sequence_view_share"),
    ("localize.drive_centring_min_s=-1", "localize.drive_centring_min_s"),
    ("localize.margin_radius_m=0", "localize.margin_radius_m"),
    ("localize.margin_radius_m=nan", "localize.margin_radius_m"),
    ("localize.prior_radius_m=0", "localize.prior_radius_m"),
    ("localize.prior_sigma_k=-1", "localize.prior_sigma_k"),
    ("localize.prior_weight=nan", "localize.prior_weight"),
    ("localize.prior_scale_floor_m=0", "localize.prior_scale_floor_m"),
    ("localize.prior_fallback_margin=-1", "localize.prior_fallback_margin"),
    ("localize.prior_outlier_m=-1", "localize.prior_outlier_m"),
    ("localize.prior_outside_m=0", "localize.prior_outside_m"),
    ("localize.prior_sequence_jump=-1", "localize.prior_sequence_jump"),
]


@pytest.mark.parametrize("override, key", BAD, ids=[o for o, _ in BAD])
def test_a_value_out_of_range_is_one_config_error_naming_the_key_and_value(override, key):
    value = override.split("=", 1)[1]
    with pytest.raises(ConfigError) as err:
        build_config("paper", None, [override])
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{key} "), msg
    shown, allowed = msg[len(key) + 1:].split(": ", 1)
    assert allowed.startswith(("give ", "must be ", "expected ")), msg
    if value.startswith("["):
        assert shown.replace(" ", "") == value.replace(" ", "")
    else:
        assert shown in (str(float(value)), str(int(float(value))) if float(value) == float(value) and abs(float(value)) != float("inf") else "")


@pytest.mark.parametrize("override", ["train.batch_size=1", "train.batch_size=0"])
def test_in_batch_infonce_needs_two_pairs_per_batch(override):
    """A batch of one pair has no in-batch negative: InfoNCE's loss is 0 and nothing trains."""
    with pytest.raises(ConfigError, match=r"^train.batch_size [01]: give an integer >= 2 \(in-batch InfoNCE"):
        build_config("tiny", None, [override])
    with pytest.raises(ConfigError, match=r"^train.batch_size 1: give an integer >= 2"):
        build_config("paper", None, ["train.warmup_fraction=0.2", "train.batch_size=1"])
    # the lazy triplet (the paper's loss, no warm-up) has its negatives per query: one query per batch trains
    assert build_config("paper", None, ["train.batch_size=1"]).train.batch_size == 1


def test_min_and_max_pairs_are_checked_together():
    with pytest.raises(ConfigError, match=r"^model.depth_max_m 10.0: give a finite depth > model.depth_min_m \(20.0 m\)$"):
        build_config("paper", None, ["model.depth_min_m=20", "model.depth_max_m=10"])
    with pytest.raises(ConfigError, match=r"^model.depth_max_m 5.0: .*> model.depth_min_m \(5.0 m\)$"):
        build_config("paper", None, ["model.depth_min_m=5", "model.depth_max_m=5"])
    with pytest.raises(ConfigError, match=r"^train.negative_radius_m 3.0: give a finite radius >= train.positive_radius_m \(4.0 m\)$"):
        build_config("paper", None, ["train.positive_radius_m=4", "train.negative_radius_m=3"])
    with pytest.raises(ConfigError, match=r"^fov.ego_box_m: expected .* each min < max, got \[0.0, 1.0, 0.0, 1.0, 1.0, 0.0\]$"):
        build_config("paper", None, ["fov.ego_box_m=[0, 1, 0, 1, 1, 0]"])


@pytest.mark.parametrize("overrides", [
    [],  # the defaults of each preset
    ["train.epochs=4", "train.lr=3e-4"],  # README
    ["model.blocks=[2, 2, 2]"],  # README
    ["train.max_minutes=5"], ["train.max_minutes=0"], ["train.num_threads=0"],
    ["localize.sequence_window=-1"], ["localize.sequence_window=0"], ["localize.keyframes_m=0"],
    ["source.sync_tolerance_ms=0"], ["train.val_fraction=0"], ["train.warmup_fraction=0"],
    ["fov.lidar_max_elevation_deg=-10"], ["model.nmf_iterations=0"], ["train.cache_refresh_steps=0"],
    ["localize.sequence_link_radius_keyframes=0"], ["localize.sequence_max_view_empty=1.01"], ["map.view_empty_warn_excess=2"], ["localize.prior_outlier_m=0"], ["model.depth_min_m=1"],
])
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_valid_values_still_load(name, overrides):
    build_config(name, None, overrides)


@pytest.mark.parametrize("override, line", [
    ("train.lr=nan", "train.lr nan: give a learning rate > 0"),
    ("train.temperature=0", "train.temperature 0.0: give a temperature > 0"),
    ("model.blocks=[]", "model.blocks []: give 3 block counts >= 1 (layer1..layer3 of the ResNet trunk), e.g. [3, 4, 6]"),
    ("fov.max_depth_m=0", "fov.max_depth_m 0.0: give a depth > 0 m"),
    ("source.sync_tolerance_ms=-1", "source.sync_tolerance_ms -1.0: give a pairing window >= 0 ms"),
    ("localize.sequence_jump=-3", "localize.sequence_jump -3.0: give a cost >= 0"),
    ("train.epochs=-1", "train.epochs -1: give an integer >= 1"),
])
def test_cli_config_refuses_a_value_out_of_range_with_one_line(run_cli, override, line):
    code, out, err = run_cli("config", "--set", override)
    assert code == 5 and out == ""
    assert err.strip().splitlines() == [f"modalink: error: {line}"]


def test_a_command_refuses_it_before_any_work(run_cli, tmp_path):
    code, out, err = run_cli("train", "--set", "train.batch_size=1", "--preset", "tiny")
    assert code == 5 and out == ""
    assert err.strip().splitlines() == [
        "modalink: error: train.batch_size 1: give an integer >= 2 (in-batch InfoNCE needs another pair as negative)"]
    code, out, err = run_cli("train", "--epochs", "0")
    assert code == 5 and err.strip().splitlines() == ["modalink: error: train.epochs 0: give an integer >= 1"]
    assert not (tmp_path / "ws").exists()


@pytest.mark.parametrize("args", [
    ["inspect", "x.mcap", "--preview-frames", "0"], ["simulate", "--out", "x.mcap", "--workers", "0"],
    ["bench", "ingest", "--size-gb", "0"], ["bench", "encode", "--batch", "0"],
])
def test_counts_out_of_range_are_usage_errors(run_cli, args):
    # these reached max() of nothing, a torch RuntimeError or a failed subprocess (internal errors)
    code, _out, err = run_cli(*args)
    assert code == 64 and "is not in the range" in err and "internal error" not in err, err


def test_encoder_workers_zero_is_refused(tmp_path):
    # build-map / localize --workers 0 ran on one in-process encoder without a word
    from pipeline.executors.encode_tasks import executor_encoder
    from schemas.errors import ConfigError

    with pytest.raises(ConfigError, match=r"--workers must be >= 1, got 0"):
        with executor_encoder(tmp_path / "model.pt", "local", None, 0):
            pass
