"""Typed configuration. Defaults reproduce the paper (ModaLink, Xie et al. 2024).

Config sections are plain frozen dataclasses so stages can take exactly the section they need and every
output manifest can embed ``asdict(config)``. Presets (``paper``, ``tiny``) and the TOML/CLI layer live in
``pipeline/config.py``; this module only defines the types and their validation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict
from typing import Any, Literal

from schemas.config_validation import apply_values
from schemas.errors import ConfigError


# --- range checks: one ConfigError line naming the key, the value and what is allowed ----------------------
# Written as ``not (lo <= x ...)`` so that NaN (every comparison false) is refused too.

def _refuse(key: str, value: Any, allowed: str) -> None:
    raise ConfigError(f"{key} {value}: {allowed}")


def check_positive(key: str, value: float, what: str = "a number", unit: str = "") -> None:
    """``value`` is finite and > 0."""
    if not (0 < value < math.inf):
        _refuse(key, value, f"give {what} > 0{unit}")


def check_non_negative(key: str, value: float, what: str = "a number", unit: str = "", zero: str = "") -> None:
    """``value`` is finite and >= 0 (``zero`` says what 0 means)."""
    if not (0 <= value < math.inf):
        _refuse(key, value, f"give {what} >= 0{unit}" + (f" ({zero})" if zero else ""))


def check_fraction(key: str, value: float, what: str = "a probability", upper_open: bool = False) -> None:
    """``value`` in [0, 1] (or [0, 1) with ``upper_open``)."""
    if not (0 <= value < 1 if upper_open else 0 <= value <= 1):
        _refuse(key, value, f"give {what} in [0, 1{')' if upper_open else ']'}")


MAX_IMAGE_PX = 8192  # a side of an encoded image: beyond any camera's crop; a larger value is a typo or a crafted file
MAX_LAYER_WIDTH = 1024  # channels of the trunk's stem (ResNet34: 64); a larger network does not fit in memory


def check_count(key: str, value: int, least: int = 1, note: str = "", most: int | None = None) -> None:
    """An integer count >= ``least`` (and <= ``most`` when given: sizes that would exhaust memory)."""
    if not (value >= least):
        _refuse(key, value, f"give an integer >= {least}" + (f" ({note})" if note else ""))
    if most is not None and not (value <= most):
        _refuse(key, value, f"give an integer <= {most}")


def check_finite(key: str, value: float) -> None:
    """``value`` is a finite number."""
    if not math.isfinite(value):
        _refuse(key, value, "give a finite number")


@dataclass(frozen=True)
class SourceConfig:
    """How a drive log is read: topic choice (None = find by message type) and sensor pairing."""

    camera_topic: str | None = None
    lidar_topic: str | None = None
    pose_topic: str | None = None
    camera_info_topic: str | None = None
    world_frame: str | None = None  # None: the pose source's own parent frame (e.g. 'map', 'odom')
    sync_tolerance_ms: float = 50.0  # camera/LiDAR nearest-stamp pairing window
    backwards_stamps: Literal["error", "drop"] = "error"  # a stream's stamps going back in time: stop, or drop those
    gnss_sigma_m: float = 3.0  # NavSatFix sigma (m) where the message's covariance is unknown; weights the smoothing
    # MCAP: "auto" stamps unread images/clouds of compressed chunks from their log times (confirmed when a
    # keyframe is read); "header" reads every header (decompresses every chunk) for logs whose offset drifts
    heavy_stamps: Literal["auto", "header"] = "auto"
    # "auto": a raw camera topic is undistorted by its CameraInfo's D (stages/sources/rectify.py);
    # "rectified": the images are used as read in P[:3, :3], for converters (e.g. kitti2bag) that store the
    # raw camera's calibration beside images rectified already
    camera_images: Literal["auto", "rectified"] = "auto"

    def __post_init__(self):
        check_non_negative("source.sync_tolerance_ms", self.sync_tolerance_ms, "a pairing window", " ms")
        check_positive("source.gnss_sigma_m", self.gnss_sigma_m, "a sigma", " m")


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframe rule: the first paired frame, then each frame >= spacing_m travelled since the last."""

    spacing_m: float = 5.0

    def __post_init__(self):
        check_positive("keyframes.spacing_m", self.spacing_m, "a spacing", " m")


@dataclass(frozen=True)
class FovConfig:
    """FoV transform (paper section III-A): projection, overlap crop, resize, depth completion."""

    lidar_max_elevation_deg: float = 5.0  # rows above this elevation are outside the LiDAR's view: cut
    out_width: int = 800  # paper: 800 x 128 (W x H) after crop
    out_height: int = 128
    completion_search_px: int = 16  # how far up/down a column the nearest valid pixel is searched
    completion_sigma_m: float = 1.0  # paper's sigma: above it the nearer (foreground) depth wins (eq. 2)
    max_depth_m: float = 80.0  # depth beyond this is treated as empty
    # uint16 depth unit in shards: 2 mm keeps up to 131 m (1 mm would clip at 65.5 m < max_depth_m).
    depth_scale_m: float = 0.002
    # Box (LiDAR frame, metres: x_min, x_max, y_min, y_max, z_min, z_max; x forward, y left, z up) holding
    # the ego vehicle: its points are dropped before any view is rendered (the car's own roof and bonnet
    # would otherwise fill the near pixels of views that look back over it).
    ego_box_m: tuple[float, ...] = (-3.0, 2.0, -1.1, 1.1, -2.0, 0.3)

    def __post_init__(self):
        if not (-90 < self.lidar_max_elevation_deg <= 90):
            _refuse("fov.lidar_max_elevation_deg", self.lidar_max_elevation_deg, "give an elevation in (-90, 90] deg")
        check_count("fov.out_width", self.out_width, most=MAX_IMAGE_PX)
        check_count("fov.out_height", self.out_height, most=MAX_IMAGE_PX)
        check_count("fov.completion_search_px", self.completion_search_px, 0, "0: no depth completion")
        check_non_negative("fov.completion_sigma_m", self.completion_sigma_m, "a sigma", " m")
        check_positive("fov.max_depth_m", self.max_depth_m, "a depth", " m")
        check_positive("fov.depth_scale_m", self.depth_scale_m, "a depth unit", " m")
        box = tuple(self.ego_box_m)
        if len(box) != 6 or not all(lo < hi for lo, hi in zip(box[0::2], box[1::2])):
            raise ConfigError(f"fov.ego_box_m: expected [x_min, x_max, y_min, y_max, z_min, z_max] with each min < max, got {list(box)}")
        object.__setattr__(self, "ego_box_m", tuple(float(v) for v in box))  # a manifest's list reads back as a tuple


@dataclass(frozen=True)
class ModelConfig:
    """The shared-weight encoder: ResNet34 trunk to layer3 -> NMF(K) -> 2 x NetVLAD."""

    preset: str = "paper"
    width: int = 64  # ResNet stem width; 64 = torchvision ResNet34 (ImageNet weights load)
    blocks: tuple[int, ...] = (3, 4, 6)  # BasicBlocks in layer1..layer3 (ResNet34)
    input_width: int = 800
    input_height: int = 128
    nmf_components: int = 16  # paper K = 16
    nmf_iterations: int = 10
    netvlad_clusters: int = 64
    depth_input: Literal["replicate3", "stem1"] = "replicate3"  # 'replicate3' (same 3-channel stem) or 'stem1' (own 1-channel stem)
    # Separate BatchNorm statistics/affine per modality (conv weights shared): closes the camera/depth
    # feature-statistics gap an untrained trunk starts with. Off = the paper (fully shared).
    modality_bn: bool = False
    depth_min_m: float = 0.0
    # Depth clipped to [min, max] and mapped linearly, inverted, to [1, 0] (near = 1, max range = 0);
    # empty pixels (no return: sky, beyond range) take depth_empty_value, i.e. "as far as it sees".
    depth_max_m: float = 80.0
    depth_empty_value: float = 0.0
    # A GeM-pooled global vector of the trunk's features (stages/encoder/pooled.py), pooled_dim long, appended
    # to the paper's descriptor with this weight; 0 = the paper's descriptor alone. Training needs
    # train.loss = 'infonce' (the pooled head trains through its own InfoNCE term).
    pooled_weight: float = 0.0
    pooled_dim: int = 256

    def __post_init__(self):
        check_count("model.width", self.width, most=MAX_LAYER_WIDTH)
        blocks = tuple(self.blocks)
        if len(blocks) != 3 or not all(b >= 1 for b in blocks):
            _refuse("model.blocks", list(blocks), "give 3 block counts >= 1 (layer1..layer3 of the ResNet trunk), e.g. [3, 4, 6]")
        # the trunk's stride is 16: a smaller input has no full feature cell
        check_count("model.input_width", self.input_width, 16, "the trunk's stride", most=MAX_IMAGE_PX)
        check_count("model.input_height", self.input_height, 16, "the trunk's stride", most=MAX_IMAGE_PX)
        check_count("model.nmf_components", self.nmf_components, most=MAX_LAYER_WIDTH)
        check_count("model.nmf_iterations", self.nmf_iterations, 0, "0: the start P alone")
        check_count("model.netvlad_clusters", self.netvlad_clusters, most=MAX_LAYER_WIDTH)
        check_non_negative("model.depth_min_m", self.depth_min_m, "a depth", " m")
        if not (self.depth_min_m < self.depth_max_m < math.inf):
            _refuse("model.depth_max_m", self.depth_max_m, f"give a finite depth > model.depth_min_m ({self.depth_min_m} m)")
        check_finite("model.depth_empty_value", self.depth_empty_value)
        if not (0 <= self.pooled_weight < math.inf):
            raise ConfigError(f"model.pooled_weight {self.pooled_weight}: must be >= 0 and finite (0 = the paper's descriptor alone)")
        if not self.pooled_dim >= 1:
            raise ConfigError(f"model.pooled_dim {self.pooled_dim}: must be >= 1")

    @property
    def feature_channels(self) -> int:
        """Channels out of layer3 (256 for the paper preset)."""
        return self.width * 4

    @property
    def descriptor_dim(self) -> int:
        """Final descriptor length: C*clusters + K*clusters (17408 for the paper preset), + pooled_dim when
        pooled_weight > 0."""
        pooled = self.pooled_dim if self.pooled_weight > 0 else 0
        return (self.feature_channels + self.nmf_components) * self.netvlad_clusters + pooled


@dataclass(frozen=True)
class TrainConfig:
    """Lazy-triplet training (paper eq. 4) with hard-negative mining."""

    epochs: int = 30
    batch_size: int = 8  # queries per step
    negatives: int = 10  # negatives per query (hard + random)
    hard_fraction: float = 0.5
    margin: float = 0.3  # paper
    positive_radius_m: float = 5.0  # paper
    negative_radius_m: float = 5.0  # paper: everything beyond 5 m is a negative
    lr: float = 1e-4  # Adam, paper
    lr_step_epochs: int = 10
    lr_gamma: float = 0.5
    # 'step' (StepLR every lr_step_epochs, the paper) | 'cosine' (after the warm-up, lr follows a cosine
    # from lr to 2 % of it over the rest of the budget: max_minutes when set, else all epochs' steps)
    lr_schedule: Literal["step", "cosine"] = "step"
    weight_decay: float = 0.0
    cache_refresh_steps: int = 200  # descriptor cache for mining refreshed this often
    val_fraction: float = 0.15
    val_threshold_m: float = 10.0
    augment_rotation_deg: float = 5.0  # paper: cloud rotated +-5 deg before projection
    augment_shift_m: float = 0.1  # paper: cloud shifted +-0.1 m
    seed: int = 0
    num_threads: int = 0  # 0 = auto: the cores not already busy (load average), at least 1
    device: Literal["auto", "cpu", "cuda"] = "auto"
    max_minutes: float = 0.0  # 0 = no time budget
    positive_choice: Literal["descriptor", "nearest"] = "descriptor"  # 'descriptor': closest cached descriptor among positives | 'nearest': nearest in space
    augment_prob: float = 0.5  # share of depth images re-projected from a perturbed cloud
    cache_rows: int = 4096  # decoded keyframes kept in memory (LRU); the rest stream from Parquet
    init_samples: int = 64  # keyframes whose features initialise the NMF basis and NetVLAD centroids
    val_block: int = 8  # validation holds out whole runs of this many consecutive keyframes
    val_every_epochs: int = 1  # validation recall every N epochs (and after the last)
    # 'lazy_triplet' (paper eq. 4, mined negatives) | 'infonce' (symmetric in-batch InfoNCE: every other
    # place in the batch is a negative; same-place pairs within negative_radius_m are left out)
    loss: Literal["lazy_triplet", "infonce"] = "lazy_triplet"
    temperature: float = 0.07  # InfoNCE
    positive_max_angle_deg: float = 0.0  # > 0: positives must also look within this angle of the query's view
    # InfoNCE positives also from virtual views (stages/training/view_pairs.py): the depth image of a nearby
    # keyframe turned to each of map.view_yaws_deg, when that heading is within positive_max_angle_deg
    view_positives: bool = False
    # how near another drive's keyframe must be for its turned views to be positives: a car driving the other
    # way is a lane over (3-4 m), beyond positive_radius_m's 3 m (stages/training/view_pairs.py)
    view_positive_radius_m: float = 5.0
    # Share of training (of max_minutes when set, else of all steps) spent warming the trunk up through an
    # auxiliary pooled head before NMF / NetVLAD are re-initialised on it (stages/training/warmup.py); 0 = off.
    warmup_fraction: float = 0.0
    aux_weight: float = 1.0  # weight of the auxiliary head's loss after the warm-up (when warmup_fraction > 0)
    augment_flip: float = 0.0  # probability of mirroring a (camera, depth) pair together
    augment_photometric: float = 0.0  # strength of exposure / gamma / white-balance jitter of camera images
    augment_shadow: float = 0.0  # probability of darkening random slanted bands of a camera image (cast shadows)
    augment_relight: float = 0.0  # probability of scaling random vertical segments of a camera image (facades in sun/shade)
    # 'fp32' | 'bf16' (trunk under bfloat16 autocast, channels_last; NMF, NetVLAD and the loss in fp32) |
    # 'auto' (bf16 where the CPU has AMX/AVX512-BF16 or on CUDA, else fp32)
    precision: Literal["fp32", "bf16", "auto"] = "fp32"

    def __post_init__(self):
        check_count("train.epochs", self.epochs)
        # in-batch InfoNCE (the loss, and the trunk warm-up whatever the loss) has no negative in a batch of one
        # pair: its loss is 0 and nothing trains (stages/training/loop.py, train_step_infonce)
        if self.loss == "infonce" or self.warmup_fraction > 0:
            check_count("train.batch_size", self.batch_size, 2, "in-batch InfoNCE needs another pair as negative")
        else:
            check_count("train.batch_size", self.batch_size)
        check_count("train.negatives", self.negatives)
        check_fraction("train.hard_fraction", self.hard_fraction, "a share")
        check_non_negative("train.margin", self.margin, "a margin")
        check_positive("train.positive_radius_m", self.positive_radius_m, "a radius", " m")
        if not (self.positive_radius_m <= self.negative_radius_m < math.inf):
            _refuse("train.negative_radius_m", self.negative_radius_m,
                    f"give a finite radius >= train.positive_radius_m ({self.positive_radius_m} m)")
        check_positive("train.lr", self.lr, "a learning rate")
        check_count("train.lr_step_epochs", self.lr_step_epochs)
        check_positive("train.lr_gamma", self.lr_gamma, "a factor")
        check_non_negative("train.weight_decay", self.weight_decay, "a weight decay")
        check_count("train.cache_refresh_steps", self.cache_refresh_steps, 0, "0: the mining cache is never refreshed")
        check_fraction("train.val_fraction", self.val_fraction, "a share", upper_open=True)
        check_positive("train.val_threshold_m", self.val_threshold_m, "a distance", " m")
        if not (0 <= self.augment_rotation_deg <= 180):
            _refuse("train.augment_rotation_deg", self.augment_rotation_deg, "give an angle in [0, 180] deg")
        check_non_negative("train.augment_shift_m", self.augment_shift_m, "a shift", " m")
        if not (0 <= self.seed <= 2**32 - 1):
            _refuse("train.seed", self.seed, f"give an integer in [0, {2**32 - 1}]")
        check_count("train.num_threads", self.num_threads, 0, "0: auto")
        check_non_negative("train.max_minutes", self.max_minutes, "a time budget", " minutes", "0: no budget")
        check_fraction("train.augment_prob", self.augment_prob)
        check_count("train.cache_rows", self.cache_rows)
        check_count("train.init_samples", self.init_samples)
        check_count("train.val_block", self.val_block)
        check_count("train.val_every_epochs", self.val_every_epochs)
        check_positive("train.temperature", self.temperature, "a temperature")
        if not (0 <= self.positive_max_angle_deg <= 180):
            _refuse("train.positive_max_angle_deg", self.positive_max_angle_deg, "give an angle in [0, 180] deg (0: any view)")
        check_positive("train.view_positive_radius_m", self.view_positive_radius_m, "a radius", " m")
        check_fraction("train.warmup_fraction", self.warmup_fraction, "a share of training", upper_open=True)
        check_non_negative("train.aux_weight", self.aux_weight, "a weight")
        check_fraction("train.augment_flip", self.augment_flip)
        check_non_negative("train.augment_photometric", self.augment_photometric, "a strength", zero="0: off")
        check_fraction("train.augment_shadow", self.augment_shadow)
        check_fraction("train.augment_relight", self.augment_relight)


def check_view_yaws(yaws_deg: tuple[float, ...], where: str) -> None:
    """A view list must be non-empty, each yaw in [-180, 360) degrees, no two the same heading (mod 360)."""
    if len(yaws_deg) == 0:
        raise ConfigError(f"{where}: give at least one view yaw, e.g. [0, 180]")
    seen: dict[float, float] = {}
    for yaw in yaws_deg:
        if not (-180.0 <= float(yaw) < 360.0):
            raise ConfigError(f"{where}: yaw {yaw:g} is out of range; give degrees in [-180, 360), e.g. [0, 90, 180, 270]")
        heading = float(yaw) % 360.0
        if heading in seen:
            raise ConfigError(f"{where}: yaw {yaw:g} repeats yaw {seen[heading]:g} (the same heading); list each view once")
        seen[heading] = float(yaw)


@dataclass(frozen=True)
class MapConfig:
    """Descriptor map index."""

    index: Literal["flat", "compact"] = "flat"  # 'flat' exact IP | 'compact' PCA-whitened + IVF/PQ
    compact_dim: int = 256
    batch_size: int = 16
    # Headings (deg about the vehicle's up axis, 0 = the real camera, positive = turned left) each keyframe
    # is rendered at from its 360 deg scan, so drives in the other direction or across find the place too.
    view_yaws_deg: tuple[float, ...] = (0.0, 180.0)
    # Each view's descriptor is the weighted mean of the descriptors of its depth image and of two more
    # rendered this many degrees to either side (weights 1/2, 1/4, 1/4; stages/index/view_jitter.py): a
    # camera never looks exactly the way the map's did. 0 = the view's own image only (encoding cost x1
    # instead of x3). Per-image recall@1 (centred, --prior none), drives 1 / 2 / 6, mean of five demo-recipe
    # models (30-70 epochs), 0 -> 10 deg: 40.9 / 21.7 / 19.1 -> 43.9 / 24.3 / 19.5 %; 10 deg with equal
    # weights 43.0 / 24.2 / 18.8 %; renders at 0, +-10 and +-20 deg, equal weights, 41.0 / 25.4 / 18.5 %.
    view_jitter_deg: float = 10.0
    # A view whose mean empty-pixel share exceeds the real view's by this much is reported (LiDAR not 360 deg).
    view_empty_warn_excess: float = 0.3

    def __post_init__(self):
        check_count("map.compact_dim", self.compact_dim)
        check_count("map.batch_size", self.batch_size)
        check_non_negative("map.view_empty_warn_excess", self.view_empty_warn_excess, "a share of pixels",
                           zero="above 1: no view is reported")
        check_view_yaws(self.view_yaws_deg, "map.view_yaws_deg")
        if not 0 <= self.view_jitter_deg < 90:
            raise ConfigError(f"map.view_jitter_deg {self.view_jitter_deg}: give an angle in [0, 90) deg (0: no jitter)")
        object.__setattr__(self, "view_yaws_deg", tuple(float(v) for v in self.view_yaws_deg))


@dataclass(frozen=True)
class LocalizeConfig:
    """Localization of a new drive's camera images against a map."""

    top_k: int = 10
    every: int = 1  # take every Nth camera frame (ignored when keyframes_m > 0)
    keyframes_m: float = 0.0  # > 0: queries every so many metres (needs the drive's poses)
    batch_size: int = 16
    # Sequence filter (stages/localize/sequence.py): look-back in query frames; 0 = each image alone;
    # -1 = derived per drive: frames covering sequence_window_keyframes map keyframe spacings at
    # sequence_typical_speed_mps (stages/localize/window.py: 20 frames at 2 Hz on 5 m keyframes, 100 at 10 Hz).
    sequence_window: int = -1
    sequence_window_keyframes: float = 20.0  # road the derived window covers, in map keyframe spacings
    sequence_typical_speed_mps: float = 10.0  # city speed (m/s) that turns that road into frames
    sequence_max_view_empty: float = 0.9  # map views this empty on average (LiDAR not 360 deg) give the smoother no evidence
    # Cost of leaving the mapped drive's chain, in units of one query's evidence. Without GNSS a jump is
    # mostly a run of wrong per-image matches: demo map, --prior none, five models, 4 -> 8 raised smoothed
    # recall@1 on the reversed drive by 4-18 points and on the same-direction and random-walk drives by 0-5;
    # 12 gave the same as 8. (Earlier, 1 -> 4: 0.63 -> 0.72.) 20 and 15 m/s max speed gave the same, 30 m/s
    # 0.02-0.05 less. Raise the speed bound for highway drives.
    sequence_jump: float = 8.0
    sequence_max_speed_mps: float = 20.0  # bounds how many map keyframes the car passes between two queries
    # "smooth": each query's match from the whole drive (forward-backward, for recorded logs); "causal":
    # from its past only, as a car would run it online. Demo, same per-image matches: 0.76 causal, 0.87 smooth.
    sequence_mode: Literal["smooth", "causal"] = "smooth"
    sequence_step_cost: float = 0.05  # per keyframe moved between two queries (demo, smoothed: 0.873 -> 0.886)
    sequence_search_k: int = 100  # per-image matches the filter weighs (demo, smoothed, cost 0.05: 50 -> 100: 0.873 -> 0.886)
    # smooth mode: a second pass that keeps the car near its own local speed along the first pass's path
    # (measured over +-sequence_speed_window queries; no odometry). Demo drive 1, four models: mean
    # recall@1 0.888 -> 0.931 (speed cost 0.4, window 20). With the reverse cost, --prior none, smoothed,
    # drives 1 / 2 / 6, two models, cost 0.4 -> 0.8: 95.8 / 91.2 / 48.8 -> 96.4 / 93.4 / 50.2 % and
    # 95.1 / 87.4 / 51.2 -> 96.4 / 90.7 / 54.0 %; 1.2-1.6 lowered drive 6 on one, 2.4 lost the path on both.
    sequence_speed_cost: float = 0.8
    sequence_speed_window: int = 20
    # Links between the chains of different mapped drives (stages/localize/links.py): views within this many
    # keyframe spacings (8 m at 5 m keyframes) and this angle of each other; crossing one costs
    # sequence_link_cost plus the step, speed and reverse costs of the move it makes, instead of a jump.
    # Two models, --prior none, smoothed, no links -> links: the random walk on a map of drive 0 and its
    # reverse (drive 2) 70.0 -> 77.9 % and 61.3 -> 61.3 %; on a map of drives 0 and 1 62.0 -> 62.0 % and
    # 57.0 -> 52.7 %, the reversed drive there 90.7 -> 89.3 % and 89.8 -> 87.9 %; on the demo's one-drive
    # map nothing changed.
    sequence_link_radius_keyframes: float = 1.6
    sequence_link_max_angle_deg: float = 60.0
    sequence_link_cost: float = 0.5
    # Per keyframe moved along a chain against the way its view looks (a car in reverse gear; see
    # stages/localize/sequence.py); 0 = both ways free. One query's evidence is at most 1, so at 1 no
    # run of look-alike images pays for a path sliding backwards. Demo model, --prior none, smoothed,
    # 0 -> 0.25 / 1 / 4: drive 1 93.8 -> 96.4 / 95.8 / 95.8 %, reversed drive 2 84.3 -> 87.1 / 91.2 /
    # 91.2 %, random walk (drive 6) 42.3 -> 46.5 / 48.8 / 49.3 %.
    sequence_reverse_cost: float = 1.0
    # Weight of each view heading's own share of a query's evidence list, scaled on its own, against the
    # list scaled as a whole (stages/localize/sequence.py): 0 = the whole list only, 1 = the shares only.
    # Smoothed recall@1 on random walks (drive 6) of three towns, --prior none, 0 / 0.5 / 1: town 0
    # 68.1 / 75.1 / 69.0 %, town 1 78.1 / 74.0 / 71.3 %, town 2 91.2 / 93.6 / 95.8 %.
    sequence_view_share: float = 0.5
    # States per keyframe spacing along a chain (stages/localize/sequence.py): with 1 the path moves whole
    # keyframes, and a car passing 0.8 spacings per frame is followed a keyframe ahead every few frames.
    # Two demo models, --prior none, smoothed, drives 1 / 2 / 6 / 7 / 8, 1 -> 3: 95.8 -> 98.7, 92.6 -> 95.6,
    # 45.5 -> 45.1, 78.6 -> 81.7, 65.3 -> 72.9 % and 96.1 -> 97.7, 92.3 -> 96.2, 46.0 -> 42.7, 73.3 -> 78.1,
    # 73.7 -> 79.7 %; with the GNSS prior the same within 0.5. 5 lost the reversed drive (a path creeping
    # along the wrong view's chain at a fifth of a keyframe per frame gathers each keyframe's evidence 5 times).
    sequence_substeps: int = 3
    # Centred search (stages/index/centred.py): a drive's query descriptors minus their own mean against the
    # flat map's rows minus theirs, for drives localized without the GNSS prior. It needs a drive long
    # enough for its mean to average over many places: drives whose query images span fewer seconds are
    # searched uncentred (on the demo a mean over 5 / 20 / 50 consecutive keyframes gave per-image recall@1
    # 12.5 / 21.3 / 26.9 % on drive 1 against 22.4 % uncentred, over the whole drive 27.6 %). Compact maps:
    # uncentred.
    drive_centring: bool = True
    drive_centring_min_s: float = 60.0
    # poses.parquet's ``margin`` (stages/localize/margin.py): a match's rivals are the listed matches more
    # than this far from it (nearer ones are the same place through a neighbouring keyframe or view)
    margin_radius_m: float = 20.0
    # GNSS prior (stages/localize/prior.py): "auto" = on when the log has GNSS and the map is georeferenced
    prior: Literal["auto", "gnss", "none"] = "auto"
    prior_radius_m: float = 50.0  # smallest search gate around the fix, m (urban-canyon GNSS is off by 20-50 m)
    prior_sigma_k: float = 3.0  # the gate is at least this many of the fix's reported sigmas
    # prior cost in descriptor-score units at d = 3 sigma of the fix (Gaussian: x (d / 3 sigma)^2, capped at 2x that
    # distance). Demo drive 1, 5 m GNSS: 0.05 / 0.1 / 0.2 -> per-image recall@1 0.915 / 0.935 / 0.951, smoothed 0.987 / 0.980 / 0.967
    prior_weight: float = 0.1
    prior_scale_floor_m: float = 10.0  # the cost scale (3 sigma) is never sharper than this, m
    # gate best score this far below the global best: search the whole map (demo drive 1, 5 m GNSS: 0.1 dropped
    # 6 % of good gates, per-image recall@1 0.935 -> 0.882; 0.2 and 1.0 gave the same)
    prior_fallback_margin: float = 0.2
    prior_outlier_m: float = 0.0  # fix this far from the smoothed path: search the whole map (0: 2 x gate radius)
    prior_outside_m: float = 300.0  # no fix within this of any map view: the drive is outside the map
    # sequence_jump while the prior is on: the fixes themselves show a car leaving and re-entering the map,
    # so the path may switch sooner (demo random walk with the prior: 4 -> 96.7 %, 8 -> 93.9 % smoothed)
    prior_sequence_jump: float = 4.0

    def __post_init__(self):
        check_count("localize.top_k", self.top_k)
        check_count("localize.every", self.every)
        check_non_negative("localize.keyframes_m", self.keyframes_m, "a distance", " m", "0: every Nth frame")
        check_count("localize.batch_size", self.batch_size)
        if not (self.sequence_window >= -1 and self.sequence_window != 1):
            # one frame leaves the filter no memory (its decay is 1 - 1/window = 0): that is each image alone
            _refuse("localize.sequence_window", self.sequence_window,
                    "give -1 (derived per drive), 0 (each image alone) or >= 2 frames")
        check_positive("localize.sequence_window_keyframes", self.sequence_window_keyframes, "a number of keyframe spacings")
        check_positive("localize.sequence_typical_speed_mps", self.sequence_typical_speed_mps, "a speed", " m/s")
        # a view at least this empty on average gives no evidence: 0 would leave every view out; above 1, none
        check_positive("localize.sequence_max_view_empty", self.sequence_max_view_empty, "a share of pixels",
                       " (above 1: no view is left out)")
        check_non_negative("localize.sequence_jump", self.sequence_jump, "a cost")
        check_positive("localize.sequence_max_speed_mps", self.sequence_max_speed_mps, "a speed", " m/s")
        check_non_negative("localize.sequence_step_cost", self.sequence_step_cost, "a cost")
        check_count("localize.sequence_search_k", self.sequence_search_k)
        check_non_negative("localize.sequence_speed_cost", self.sequence_speed_cost, "a cost")
        check_count("localize.sequence_substeps", self.sequence_substeps, 1, "states per keyframe spacing", most=16)
        check_count("localize.sequence_speed_window", self.sequence_speed_window, 0, "queries on each side")
        check_positive("localize.prior_radius_m", self.prior_radius_m, "a radius", " m")
        check_non_negative("localize.prior_sigma_k", self.prior_sigma_k, "a number of sigmas")
        check_non_negative("localize.prior_weight", self.prior_weight, "a weight")
        check_positive("localize.prior_scale_floor_m", self.prior_scale_floor_m, "a distance", " m")
        check_non_negative("localize.prior_fallback_margin", self.prior_fallback_margin, "a score margin")
        check_non_negative("localize.prior_outlier_m", self.prior_outlier_m, "a distance", " m", "0: 2 x the gate radius")
        check_positive("localize.prior_outside_m", self.prior_outside_m, "a distance", " m")
        check_non_negative("localize.prior_sequence_jump", self.prior_sequence_jump, "a cost")
        if not (0 < self.margin_radius_m < math.inf):
            raise ConfigError(f"localize.margin_radius_m {self.margin_radius_m}: give a radius > 0 m")
        if not (0 <= self.sequence_link_radius_keyframes < math.inf):
            raise ConfigError(f"localize.sequence_link_radius_keyframes {self.sequence_link_radius_keyframes}: "
                              "give >= 0 keyframe spacings (0: no links between mapped drives)")
        if not 0 < self.sequence_link_max_angle_deg <= 180:
            raise ConfigError(f"localize.sequence_link_max_angle_deg {self.sequence_link_max_angle_deg}: give an angle in (0, 180]")
        if not (0 <= self.sequence_link_cost < math.inf):
            raise ConfigError(f"localize.sequence_link_cost {self.sequence_link_cost}: give a cost >= 0")
        if not 0 <= self.sequence_view_share <= 1:
            raise ConfigError(f"localize.sequence_view_share {self.sequence_view_share}: give a weight in [0, 1]")
        if not (0 <= self.sequence_reverse_cost < math.inf):
            raise ConfigError(f"localize.sequence_reverse_cost {self.sequence_reverse_cost}: give a cost >= 0")
        if not (0 <= self.drive_centring_min_s < math.inf):
            raise ConfigError(f"localize.drive_centring_min_s {self.drive_centring_min_s}: give a duration >= 0 s")


@dataclass(frozen=True)
class ModalinkConfig:
    """All sections; written into every output manifest."""

    preset: str = "paper"
    source: SourceConfig = field(default_factory=SourceConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    fov: FovConfig = field(default_factory=FovConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    map: MapConfig = field(default_factory=MapConfig)
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)

    def to_dict(self) -> dict[str, Any]:
        """A JSON/TOML-ready dict (tuples become lists)."""
        return _plain(asdict(self))


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def apply_mapping(obj: Any, values: dict[str, Any], where: str) -> Any:
    """Return a copy of dataclass ``obj`` with ``values`` (nested dicts for nested sections) applied.

    Checked against the field types (schemas/config_validation.py): unknown keys, wrong types and unknown
    choices raise :class:`ConfigError` naming ``where``, the key, the value given and what is allowed.
    """
    return apply_values(obj, values, where)
