"""Profiles: one source of truth for every size, count and width in the workbook.

A profile is a frozen dataclass composed of one dataclass per concern (data, model, train).
Three profiles exist:

- ``smoke``: 16^3 grid, 32x32 images, a handful of scenes; each notebook in about a minute.
- ``cpu``:   32^3 grid, 64x64 images, hundreds of scenes; the default, sized for a 2-core CPU.
- ``paper``: 64^3 grid, 128x128 images, the layer widths of the paper's supplementary tables;
  meant for a GPU (it builds and runs a step on the CPU).

The notebooks pick a profile with ``PROFILE = os.environ.get("GARNET_PROFILE", "cpu")`` in their
``parameters`` cell, so that notebook tests run under ``smoke``. ``config_hash`` names cached
artifacts: a change of any field gives a new cache key, never a silent reuse.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field, replace

PROFILES = ("smoke", "cpu", "paper")
ENVIRONMENTS = ("single", "multi")  # the environments of Table 1 (notebooks 01 and 03 loop over them)
ROOMS = "rooms"  # the cluttered room sub-scenes, the stand-in for SUNCG (Table 2, notebook 07)
ALL_ENVIRONMENTS = ENVIRONMENTS + (ROOMS,)  # every environment a data set, a training or a test can name
SINGLE_CATEGORIES = ("chair", "car", "airplane")
MULTI_CATEGORIES = ("helmet", "mug", "bowl", "camera")
CATEGORIES = SINGLE_CATEGORIES + MULTI_CATEGORIES


def multi_class_index(category_index):
    """Category indices into :data:`CATEGORIES` (as the data sets store them, ``-1``: no object) ->
    class indices into :data:`MULTI_CATEGORIES` (the 4 classes of the segmentation head), ``-1``
    kept. Works on ints, numpy arrays and torch tensors; a single-object category is a ValueError."""
    off = len(SINGLE_CATEGORIES)
    bad = (category_index >= 0) & (category_index < off) | (category_index >= len(CATEGORIES)) | (category_index < -1)
    if bool(bad.any() if hasattr(bad, "any") else bad):
        raise ValueError(f"multi_class_index: expected indices of {MULTI_CATEGORIES} in CATEGORIES "
                         f"({off}..{len(CATEGORIES) - 1}) or -1, got {category_index!r}")
    return (category_index >= 0) * (category_index - off + 1) - 1


@dataclass(frozen=True)
class DataConfig:
    """What is rendered and voxelized."""

    image_size: int = 64  # H = W of rendered views
    grid_size: int = 32  # S: the memory grid and ground truth are S^3
    n_train: dict = field(default_factory=lambda: {"single": 480, "multi": 320})
    n_test: dict = field(default_factory=lambda: {"single": 120, "multi": 120})
    n_val: dict = field(default_factory=lambda: {"single": 40, "multi": 40})  # held out: when to stop training
    fov_deg: float = 30.0  # full field of view of the pinhole camera
    radius: float = 2.0  # camera distance from the origin (world units)
    grid_extent: float = 1.0  # side of the cubic memory grid, centered at the origin
    elevations: tuple = (20.0, 40.0, 60.0)
    azimuth_step: float = 20.0  # 18 azimuths 0, 20, ..., 340
    seq_len: int = 4  # T: views per training sequence
    shard_size: int = 40  # scenes per cache shard


@dataclass(frozen=True)
class ModelConfig:
    """Widths of the networks; ``paper`` uses the supplementary tables' widths."""

    gru_channels: int = 16  # paper: 1x1x1 conv to 16 channels, ConvGRU 16 channels
    unet3d_channels: tuple = (16, 32, 64, 128)  # encoder widths, each a stride-2 4^3 conv
    unet3d_bottleneck: int = 128
    depthnet_channels: tuple = (32, 64, 128, 256)  # 2D U-Net encoder widths
    lstm_hidden: int = 512  # paper: 4096
    lstm_encoder_channels: tuple = (32, 64, 64, 128, 128, 128, 256)  # paper: 64..512
    lstm_decoder_channels: tuple = (64, 64, 32, 32, 16, 16, 16)
    lsm_feature_channels: int = 16  # 2D U-Net features unprojected by LSM (its paper: 32)
    embed_dim: int = 16  # segmentation embedding (authors: 28)
    n_classes: int = 4  # per-voxel class logits (helmet, mug, bowl, camera)
    policy_fc: int = 512  # hidden width of the policy's two fc layers (paper: 4096)
    norm: str = "layer"  # norm of the U-Nets and encoders: layer (GroupNorm(1)), group, batch, none
    gru_norm: str = "none"  # ConvGRU pre-activation norm: none (the paper's equations) or layer


#: The learning-rate schedules of :class:`TrainConfig` (``lr_schedule``).
LR_SCHEDULES = ("constant", "cosine")
#: The fields of :class:`TrainConfig` that shape the schedule; a constant-rate run's identity leaves
#: them out (:func:`garnet_lib.checkpoints.run_config`), so it keeps the identity it always had.
LR_SCHEDULE_FIELDS = ("lr_schedule", "lr_warmup", "lr_horizon", "lr_final")


@dataclass(frozen=True)
class TrainConfig:
    """Optimization; bf16 autocast and channels_last_3d where the CPU supports them."""

    batch_size: int = 4
    iterations: int = 750  # cpu: ~30 minutes for the nine trainings of notebook 03
    lr: float = 1e-3
    pos_weight: float = 2.0  # positive weight of the occupancy cross-entropy
    iou_threshold: float = 0.4  # one fixed threshold for every table, as 3D-R2N2 (p >= 0.4)
    amp: str = "auto"  # "auto": bf16 where supported, "off": fp32
    channels_last: bool = True
    log_every: int = 25
    freeze: tuple = ()  # submodules whose weights stay fixed, e.g. ("depthnet",) (names of named_modules)
    # The learning rate over a run (garnet_lib.train.learning_rate): "constant" (lr throughout), or
    # "cosine": a linear warm-up over lr_warmup iterations, then a cosine decay from lr to
    # lr * lr_final at iteration lr_horizon (the run's cap, not a chunk of it, so that a chunked or
    # resumed run follows one curve; 0: the run's own length), and lr * lr_final after it.
    lr_schedule: str = "constant"
    lr_warmup: int = 0
    lr_horizon: int = 0
    lr_final: float = 0.05

    def __post_init__(self):
        def positive_int(name, minimum=1):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
                raise ValueError(f"train.{name} must be an integer >= {minimum}, got {v!r}")

        positive_int("batch_size")
        positive_int("iterations", 0)
        positive_int("log_every")
        for name in ("lr", "pos_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < float("inf"):
                raise ValueError(f"train.{name} must be a positive number, got {v!r}")
        if not isinstance(self.iou_threshold, (int, float)) or not 0 < self.iou_threshold < 1:
            raise ValueError(f"train.iou_threshold must be in (0, 1), got {self.iou_threshold!r}")
        if isinstance(self.freeze, (list, str)):  # a JSON/CLI list, or one name
            object.__setattr__(self, "freeze", (self.freeze,) if isinstance(self.freeze, str) else tuple(self.freeze))
        if not isinstance(self.freeze, tuple) or not all(isinstance(n, str) and n for n in self.freeze):
            raise ValueError(f"train.freeze must be a tuple of submodule names, got {self.freeze!r}")
        if self.amp not in ("auto", "off", "bf16"):
            raise ValueError(f"train.amp must be one of auto, off, bf16; got {self.amp!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"train.lr_schedule must be one of {', '.join(LR_SCHEDULES)}; got {self.lr_schedule!r}")
        positive_int("lr_warmup", 0)
        positive_int("lr_horizon", 0)
        if self.lr_horizon and self.lr_warmup >= self.lr_horizon:
            raise ValueError(f"train.lr_warmup ({self.lr_warmup}) must be below train.lr_horizon ({self.lr_horizon})")
        if isinstance(self.lr_final, bool) or not isinstance(self.lr_final, (int, float)) or not 0 <= self.lr_final <= 1:
            raise ValueError(f"train.lr_final must be a fraction in [0, 1], got {self.lr_final!r}")


@dataclass(frozen=True)
class Profile:
    name: str
    data: DataConfig
    model: ModelConfig
    train: TrainConfig

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def with_overrides(self, **sections) -> "Profile":
        """``profile.with_overrides(train={"iterations": 10})`` returns a modified copy."""
        new = {}
        for key, values in sections.items():
            if key not in ("data", "model", "train"):
                raise ValueError(f"unknown config section {key!r}; expected one of data, model, train")
            current = getattr(self, key)
            names = {f.name for f in dataclasses.fields(current)}
            bad = set(values) - names
            if bad:
                raise ValueError(f"unknown {key} fields {sorted(bad)}; allowed: {sorted(names)}")
            new[key] = replace(current, **values)
        return replace(self, **new)


def _smoke() -> Profile:
    return Profile(
        name="smoke",
        data=DataConfig(
            image_size=32,
            grid_size=16,
            n_train={"single": 12, "multi": 12},
            n_test={"single": 6, "multi": 6},
            n_val={"single": 4, "multi": 4},
            shard_size=6,
        ),
        model=ModelConfig(
            gru_channels=8,
            unet3d_channels=(8, 16),
            unet3d_bottleneck=16,
            depthnet_channels=(8, 16, 32),
            lstm_hidden=64,
            lstm_encoder_channels=(8, 16, 16, 32),
            lstm_decoder_channels=(16, 16, 8, 8),
            lsm_feature_channels=8,
            embed_dim=8,
            policy_fc=64,
        ),
        train=TrainConfig(batch_size=2, iterations=6, log_every=2),
    )


def _cpu() -> Profile:
    return Profile(name="cpu", data=DataConfig(), model=ModelConfig(), train=TrainConfig())


def _paper() -> Profile:
    return Profile(
        name="paper",
        data=DataConfig(
            image_size=128,
            grid_size=64,
            n_train={"single": 2000, "multi": 232},  # the paper: 332 two-object scenes, 70% train
            n_test={"single": 400, "multi": 100},
            n_val={"single": 200, "multi": 40},
            shard_size=20,
        ),
        model=ModelConfig(
            gru_channels=16,
            unet3d_channels=(16, 32, 64, 128, 256),
            unet3d_bottleneck=256,
            depthnet_channels=(64, 128, 256, 512, 512, 512, 512),
            lstm_hidden=4096,
            lstm_encoder_channels=(64, 128, 128, 256, 256, 256, 512),
            lstm_decoder_channels=(128, 128, 64, 64, 32, 32, 32),
            lsm_feature_channels=32,
            embed_dim=28,
            policy_fc=4096,
        ),
        train=TrainConfig(batch_size=4, iterations=10000, lr=2e-4),
    )


_BUILDERS = {"smoke": _smoke, "cpu": _cpu, "paper": _paper}


@dataclass(frozen=True)
class RoomConfig:
    """The ``rooms`` environment (:mod:`garnet_lib.rooms`): counts and sampling ranges.

    Kept out of :class:`Profile` on purpose: a profile's fields name every cached data set and
    checkpoint of the other environments, which must not change when the rooms do. Its own hash
    (with :data:`garnet_lib.data.ROOMS_GENERATOR_VERSION`) names the rooms' cache folder.
    Lengths are in units of the memory grid's side (``DataConfig.grid_extent``); a sub-scene is the
    cube ``[-E/2, E/2]^3`` around the object of interest.
    """

    n_train: int = 200
    n_test: int = 50
    n_val: int = 10
    object_size: tuple = (0.38, 0.5)  # largest side of the object of interest
    clutter: tuple = (4, 7)  # pieces of clutter per room, inclusive (fewer when no place is left)
    clutter_size: tuple = (0.22, 0.6)  # largest side of a piece of clutter
    clutter_distance: tuple = (0.3, 0.8)  # horizontal distance of a piece's center from the object's
    walls: tuple = (0.25, 0.45, 0.3)  # probabilities of 0, 1, 2 walls
    wall_distance: tuple = (0.42, 0.65)  # horizontal distance of a wall from the object's center
    wall_height: float = 1.6
    room_half_size: float = 2.5  # the floor's half side where no wall bounds it
    gap: float = 0.02  # least horizontal gap between two footprints, and between a footprint and a wall

    def __post_init__(self):
        for name in ("n_train", "n_test", "n_val"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"rooms.{name} must be an integer >= 1, got {v!r}")
        for name in ("object_size", "clutter_size", "clutter_distance", "wall_distance", "clutter"):
            v = getattr(self, name)
            if len(v) != 2 or not 0 <= v[0] <= v[1]:
                raise ValueError(f"rooms.{name} must be a range (low, high) with 0 <= low <= high, got {v!r}")
        if len(self.walls) != 3 or min(self.walls) < 0 or abs(sum(self.walls) - 1) > 1e-9:
            raise ValueError(f"rooms.walls must be 3 probabilities (0, 1, 2 walls) summing to 1, got {self.walls!r}")


ROOM_CONFIGS = {"smoke": RoomConfig(n_train=10, n_test=4, n_val=2), "cpu": RoomConfig(),
                "paper": RoomConfig(n_train=1500, n_test=300, n_val=100)}


def room_config(profile_name: str) -> RoomConfig:
    """The :class:`RoomConfig` of a profile (by name)."""
    if profile_name not in ROOM_CONFIGS:
        raise ValueError(f"unknown profile {profile_name!r}; allowed profiles: {', '.join(PROFILES)}")
    return ROOM_CONFIGS[profile_name]


@dataclass(frozen=True)
class NotebookBudget:
    """How much of each study a notebook runs on a profile: counts and ratios that size a study but
    name no cached data set or checkpoint.

    Kept out of :class:`Profile` for the reason :class:`RoomConfig` is: a profile's fields enter
    every run's identity. The training lengths derived here (:meth:`pretrain_depth`,
    :meth:`noise_iterations`, ...) do enter the identity of the runs they size, as any run's length.
    Ratios are of ours' iterations (``profile.train.iterations``).
    """

    visibility_scenes: int = 24  # notebook 01: scenes per environment of the visibility study
    data_workers: int = 2  # notebook 01: processes generating the data sets (1: in the kernel)
    depthnet_pretrain: int = 16  # notebook 03: depthnet pretraining iterations, times ours'
    segmentation: tuple = (2, 3)  # notebook 04: the segmentation fine-tune trains ours' * 2 // 3 (at least 1)
    noise: int = 3  # notebook 06: the noise fine-tune trains ours' // 3 (at least 1)
    policy_episodes: int = 2560  # notebook 05: REINFORCE training episodes per policy
    policy_test_scenes: int = 48  # notebook 05: test scenes per environment
    policy_first_views: int = 3  # notebook 05: first views per test scene
    policy_val_scenes: int = 8  # notebook 05: val scenes per environment (oneway's direction, the tree policy's check)
    policy_val_first_views: int = 2  # notebook 05: first views per val scene
    policy_tree_scenes: int = 48  # notebook 05: training scenes whose search trees train the tree policy
    policy_tree_first_views: int = 2  # notebook 05: first views per such scene
    policy_tree_steps: int = 600  # notebook 05: the tree policy's updates (batches of 16 trees)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int) and (isinstance(v, bool) or v < 1):
                raise ValueError(f"budget.{f.name} must be an integer >= 1, got {v!r}")

    def pretrain_depth(self, iterations: int) -> int:
        """Depthnet pretraining iterations for ours' ``iterations``."""
        return self.depthnet_pretrain * int(iterations)

    def segmentation_iterations(self, iterations: int) -> int:
        """The segmentation fine-tune's iterations for ours' ``iterations``."""
        num, den = self.segmentation
        return max(1, num * int(iterations) // den)

    def noise_iterations(self, iterations: int) -> int:
        """The noise fine-tune's iterations for ours' ``iterations``."""
        return max(1, int(iterations) // self.noise)


BUDGETS = {"smoke": NotebookBudget(visibility_scenes=3, data_workers=1, policy_episodes=16, policy_test_scenes=2,
                                   policy_first_views=2, policy_val_scenes=2, policy_val_first_views=1,
                                   policy_tree_scenes=3, policy_tree_first_views=1, policy_tree_steps=30),
           "cpu": NotebookBudget(),
           "paper": NotebookBudget(policy_episodes=40000, policy_test_scenes=100, policy_first_views=5,
                                   policy_val_scenes=40, policy_val_first_views=3, policy_tree_scenes=400,
                                   policy_tree_first_views=3)}


def budget(profile_name: str) -> NotebookBudget:
    """The :class:`NotebookBudget` of a profile (by name)."""
    if profile_name not in BUDGETS:
        raise ValueError(f"unknown profile {profile_name!r}; allowed profiles: {', '.join(PROFILES)}")
    return BUDGETS[profile_name]


def get_profile(name: str | None = None) -> Profile:
    """Return a profile by name; ``None`` reads ``GARNET_PROFILE`` (default ``cpu``)."""
    if name is None:
        name = os.environ.get("GARNET_PROFILE", "cpu")
    if name not in _BUILDERS:
        raise ValueError(f"unknown profile {name!r}; allowed profiles: {', '.join(PROFILES)}")
    profile = _BUILDERS[name]()
    check_grid_size(profile.data.grid_size, len(profile.model.unet3d_channels))
    return profile


def check_grid_size(grid_size: int, n_down: int) -> None:
    """The 3D U-Net halves the grid ``n_down`` times: S must be divisible by 2**n_down."""
    if not isinstance(grid_size, int) or grid_size < 8 or grid_size % (2 ** n_down):
        allowed = [s for s in (16, 32, 48, 64, 96, 128) if s % (2 ** n_down) == 0]
        raise ValueError(
            f"grid size {grid_size!r} cannot be halved {n_down} times by the 3D U-Net; "
            f"use a multiple of {2 ** n_down}, e.g. one of {allowed}"
        )


def config_hash(*parts) -> str:
    """A short stable hash of dataclasses / dicts / strings, for cache keys."""
    def norm(p):
        if dataclasses.is_dataclass(p):
            return dataclasses.asdict(p)
        return p

    blob = json.dumps([norm(p) for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]
