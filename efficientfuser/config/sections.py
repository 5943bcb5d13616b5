"""The sections of a configuration: the network, the data, the training, the control and the
agent (camera rig and route planner). Defaults are the paper's (and TCP's)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar, Optional

from efficientfuser.config.validation import ConfigSection, _check

# every EfficientViT (MSRA) variant: three stages after the patch embedding, local attention in
# 7x7 windows at ImageNet's 224 (the size of the attention-bias tables in timm's weights)
IMAGE_STAGES = 3
IMAGENET_WINDOW = 7
FUTURE_HEADS = ("mlp", "tcp_gru")  # model.future_head (model/heads.py)
INITS = ("normal", "normal_0.02", "uniform")  # model.init (model/efficientfuser.py: init_linear)


@dataclass
class ModelConfig(ConfigSection):
    """The network (paper section 2). Sizes are (height, width) in pixels."""

    _section: ClassVar[str] = "model"
    main_backbone: str = "efficientvit_m1"  # timm name, main (front) view
    focus_backbone: str = "efficientvit_m0"  # timm name, focus (zoomed front) view
    main_size: tuple[int, int] = (256, 256)
    focus_size: tuple[int, int] = (256, 256)
    attention_window: int = IMAGENET_WINDOW  # the backbones' local attention window (timm's and
    # ImageNet's 7); a stage whose grid fits in it attends
    # over the whole grid, else over padded windows
    focus_view: bool = True  # False: the main camera alone (no focus backbone,
    # no fusion, no focus tokens; the ablation of the
    # focus view)
    cross_attention: bool = True  # fuse the two views after every backbone stage
    cross_attention_heads: int = 4
    cross_attention_pool0: int = 2  # key/value pooling of the stage-0 maps (1 = none)
    decoder_depth: int = 8
    decoder_head_dim: int = 32  # heads = width / head_dim (width = last-stage width)
    mlp_ratio: float = 4.0
    learnable_tokens: bool = True  # False: the "no learnable vector" ablation
    num_pred_tokens: int = 2  # [waypoint token, control token]
    num_waypoints: int = 4  # 0.5 s apart (2 Hz)
    gru_hidden: int = 256
    head_hidden: int = 256
    feature_dim: int = 256  # the expert's latent (Roach: 256)
    future_steps: int = 4  # future control steps supervised
    future_head: str = "mlp"  # the future control steps: "mlp" (one layer a step
    # on [X_c, waypoint GRU state]) | "tcp_gru" (TCP's
    # control GRU with waypoint-guided attention over
    # the image tokens; +0.72 M parameters)
    init: str = "normal"  # the linear layers not taken from ImageNet backbones
    # (fusion, decoder, heads): "normal" (Gaussian, cut at
    # 2 sd, with PyTorch's fan-in variance), "normal_0.02"
    # (std 0.02, biases 0: trains the demo far worse) or
    # "uniform" (PyTorch's default)
    k_c: float = 1.0  # loss estimator scale of the control loss (eq. 4)
    k_w: float = 1.0  # loss estimator scale of the waypoint loss (eq. 4)
    pretrained: Optional[str] = None  # None | "timm-hub" | path to a timm checkpoint file
    focus_pretrained: Optional[str] = None  # same, for the focus backbone (None: as `pretrained`
    # when that is "timm-hub", else none)

    def validate(self) -> None:
        s = self._section
        for name in ("main_size", "focus_size"):
            size = tuple(int(v) for v in getattr(self, name))
            _check(
                len(size) == 2 and all(v >= 32 and v % 32 == 0 for v in size),
                s,
                name,
                f"must be [height, width], multiples of 32 and >= 32, got {list(size)}",
            )
            setattr(self, name, size)
        for name in ("main_backbone", "focus_backbone"):
            value = getattr(self, name)
            _check(
                value.startswith("efficientvit_m") and value[-1:] in "012345",
                s,
                name,
                f"must be one of efficientvit_m0..m5, got {value!r}",
            )
        _check(self.decoder_depth >= 1, s, "decoder_depth", f"must be >= 1, got {self.decoder_depth}")
        _check(self.num_pred_tokens == 2, s, "num_pred_tokens", "must be 2 (waypoint, control)")
        _check(self.num_waypoints >= 1, s, "num_waypoints", "must be >= 1")
        _check(
            0 <= self.future_steps <= self.num_waypoints,
            s,
            "future_steps",
            f"must be in [0, num_waypoints={self.num_waypoints}]",
        )
        _check(
            self.future_head in FUTURE_HEADS,
            s,
            "future_head",
            f"must be one of {FUTURE_HEADS}, got {self.future_head!r}",
        )
        _check(self.init in INITS, s, "init", f"must be one of {INITS}, got {self.init!r}")
        _check(self.cross_attention_pool0 >= 1, s, "cross_attention_pool0", "must be >= 1")
        for name in ("cross_attention_heads", "gru_hidden", "head_hidden", "feature_dim"):
            _check(getattr(self, name) >= 1, s, name, f"must be >= 1, got {getattr(self, name)}")
        _check(self.attention_window >= 1, s, "attention_window", f"must be >= 1, got {self.attention_window}")
        _check(
            self.attention_window == IMAGENET_WINDOW or not (self.pretrained or self.focus_pretrained),
            s,
            "attention_window",
            f"ImageNet weights hold {IMAGENET_WINDOW}x{IMAGENET_WINDOW} attention-bias "
            f"tables: keep {IMAGENET_WINDOW} with model.pretrained, got {self.attention_window}",
        )
        _check(self.decoder_head_dim >= 8, s, "decoder_head_dim", "must be >= 8")
        _check(self.mlp_ratio > 0, s, "mlp_ratio", "must be > 0")
        for name in ("k_c", "k_w"):
            _check(getattr(self, name) > 0, s, name, "must be > 0")


@dataclass
class DataConfig(ConfigSection):
    """How camera images and measurements become model inputs (shared by dataset and agents)."""

    _section: ClassVar[str] = "data"
    augments: ClassVar[tuple[str, ...]] = ("none", "jitter", "tcp")
    augment_schedules: ClassVar[tuple[str, ...]] = ("epoch", "run")
    camera_size: tuple[int, int] = (256, 900)  # (H, W) of the recorded front camera (TCP)
    recorded_size: tuple[int, int] = (0, 0)  # (H, W) the front camera records at when that is
    # not camera_size (Bench2Drive: 900x1600): each frame is resized to camera_size before the
    # views are cut, in training and driving alike; (0, 0): camera_size
    focus_crop: float = 0.5  # focus view = centre crop of this fraction of
    # the main crop, resized to model.focus_size
    speed_scale: float = 12.0  # speed input = speed / speed_scale (TCP)
    # augmentation of training samples (data/augment.py): "none", "jitter" (this project's
    # colour jitter) or "tcp" (TCP's imgaug pipeline, data/tcp_augment.py); older configs' true /
    # false are read as "jitter" / "none"
    augment: bool | str = "jitter"
    augment_schedule: str = "epoch"  # "tcp": TCP's image count, which sets the ops'
    # strength: "epoch" as TCP ran (per loader
    # worker, from 0 each epoch: index / workers),
    # "run" one count over the run (epoch x len + index)
    augment_workers: int = 8  # "tcp", "epoch": loader workers x processes the
    # count is spread over (TCP: 8 a process)
    waypoint_stride: int = 1  # recorded frames from one waypoint (and future
    # control step) to the next: 1 for TCP's 2 Hz
    # data; control.waypoint_dt = stride x frame step
    stationary_keep: float = 1.0  # training keeps this fraction of the frames where
    # the ego stands and the expert keeps braking
    # sampling weights of route folders in training: {glob: w}, the glob matched (fnmatch, `*`
    # crosses `/`) against each route folder's path under the data root, the first match wins,
    # unmatched folders weigh 1; an epoch draws each sample w times on average (0: never) and
    # has round(sum of the weights) samples. E.g. {"expert/*": 0.5, "interventions*": 3}
    weights: dict[str, float] = field(default_factory=dict)
    gps_scale: tuple[float, float] = (111324.60662786, 111319.490945)  # deg -> m (lat, lon)

    @property
    def recorded_hw(self) -> tuple[int, int]:
        """(H, W) of the front camera's frames as recorded: recorded_size, or camera_size."""
        return self.camera_size if tuple(self.recorded_size) == (0, 0) else tuple(self.recorded_size)

    def validate(self) -> None:
        s = self._section
        if isinstance(self.augment, bool):  # configs from before the kinds: true was the jitter
            self.augment = "jitter" if self.augment else "none"
        _check(
            self.augment in self.augments,
            s,
            "augment",
            f"must be one of {', '.join(self.augments)}, got {self.augment!r}",
        )
        _check(
            self.augment_schedule in self.augment_schedules,
            s,
            "augment_schedule",
            f"must be one of {', '.join(self.augment_schedules)}, got {self.augment_schedule!r}",
        )
        _check(self.augment_workers >= 1, s, "augment_workers", f"must be >= 1, got {self.augment_workers}")
        self.camera_size = tuple(int(v) for v in self.camera_size)
        self.recorded_size = tuple(int(v) for v in self.recorded_size)
        _check(
            self.recorded_size == (0, 0) or (len(self.recorded_size) == 2 and min(self.recorded_size) >= 32),
            s,
            "recorded_size",
            f"must be [height, width] >= 32, or [0, 0] (camera_size), got {list(self.recorded_size)}",
        )
        self.gps_scale = tuple(float(v) for v in self.gps_scale)
        _check(
            len(self.camera_size) == 2 and min(self.camera_size) >= 32,
            s,
            "camera_size",
            f"must be [height, width] >= 32, got {list(self.camera_size)}",
        )
        _check(0.1 <= self.focus_crop <= 1.0, s, "focus_crop", f"must be in [0.1, 1], got {self.focus_crop}")
        _check(self.speed_scale > 0, s, "speed_scale", "must be > 0")
        _check(all(v > 0 for v in self.gps_scale), s, "gps_scale", f"must be > 0, got {list(self.gps_scale)}")
        _check(self.waypoint_stride >= 1, s, "waypoint_stride", f"must be >= 1, got {self.waypoint_stride}")
        _check(
            0.0 < self.stationary_keep <= 1.0, s, "stationary_keep", f"must be in (0, 1], got {self.stationary_keep}"
        )
        _check(
            isinstance(self.weights, dict), s, "weights", f"must be a mapping of glob -> weight, got {self.weights!r}"
        )
        for pattern, weight in self.weights.items():
            _check(
                isinstance(pattern, str) and pattern != "",
                s,
                "weights",
                f"keys must be non-empty globs, got {pattern!r}",
            )
            _check(
                isinstance(weight, (int, float)) and not isinstance(weight, bool) and weight >= 0,
                s,
                f"weights[{pattern!r}]",
                f"must be a number >= 0, got {weight!r}",
            )
        self.weights = {p: float(w) for p, w in self.weights.items()}


@dataclass
class LossConfig(ConfigSection):
    """Loss weights (TCP's, and the loss estimator's), and the control target of samples
    without Beta targets."""

    _section: ClassVar[str] = "train.loss"
    waypoint: float = 1.0
    control: float = 1.0
    future_control: float = 1.0
    speed: float = 0.05
    feature: float = 0.05
    traj_feature: float = 0.05
    future_feature: float = 0.05
    value: float = 0.001
    loss_estimator: float = 1.0
    # samples without Beta targets (has_dist 0): 0 = L1 on the Beta mean; k > 0 = the same KL as
    # with targets, against Beta(1 + k m, 1 + k (1 - m)) whose mode m is the expert's action
    action_concentration: float = 0.0

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            _check(getattr(self, f.name) >= 0, self._section, f.name, "must be >= 0")


# Lightning's precision names (lightning.fabric.connector), listed here so that reading a
# config does not import Lightning
PRECISIONS = ("32-true", "16-mixed", "bf16-mixed", "16-true", "bf16-true", "64-true")


@dataclass
class TrainConfig(ConfigSection):
    """The paper's recipe by default: Adam, wd 1e-7, 5e-4 for 60 epochs then 1e-4, halved every 30."""

    _section: ClassVar[str] = "train"
    epochs: int = 120
    lr: float = 5e-4
    lr_second_phase: float = 1e-4
    second_phase_epoch: int = 60
    halve_every: int = 30
    weight_decay: float = 1e-7
    batch_size: int = 256  # the effective batch
    micro_batch_size: Optional[int] = None  # per device per step; accumulate to batch_size
    num_workers: int = 4
    precision: str = "32-true"  # any Lightning precision: 16-mixed, bf16-mixed, ...
    seed: int = 0
    val_every: int = 1
    max_steps: int = -1  # -1: run all epochs
    ema_decay: float = 0.0  # > 0: export (last/, best/) and validate an exponential
    # moving average of the weights, updated every step
    channels_last: bool = False  # NHWC images and conv weights: ~20 % faster steps on CPU
    freeze_image_stages: int = 0  # fine-tuning: hold the image path's first N stages
    # fixed (both views' patch embedding, stages 0..N-1 and
    # the fusion after each; eval-mode BatchNorm); 0: none
    checkpoint_every_epochs: int = 1  # checkpoints/last.ckpt (the state --resume continues)
    # after every N-th epoch ...
    checkpoint_every_steps: int = 0  # ... and every N optimizer steps within one (long
    # epochs); 0: at epoch ends only
    loss: LossConfig = field(default_factory=LossConfig)

    def validate(self) -> None:
        s = self._section
        _check(self.epochs >= 1, s, "epochs", "must be >= 1")
        _check(self.lr > 0, s, "lr", f"must be > 0, got {self.lr}")
        _check(self.lr_second_phase > 0, s, "lr_second_phase", f"must be > 0, got {self.lr_second_phase}")
        _check(self.second_phase_epoch >= 0, s, "second_phase_epoch", f"must be >= 0, got {self.second_phase_epoch}")
        _check(self.halve_every >= 1, s, "halve_every", "must be >= 1")
        _check(0 <= self.seed < 2**32, s, "seed", f"must be in [0, 2^32), got {self.seed}")
        _check(self.val_every >= 1, s, "val_every", f"must be >= 1 (validate every N epochs), got {self.val_every}")
        _check(
            self.max_steps == -1 or self.max_steps >= 1,
            s,
            "max_steps",
            f"must be -1 (all epochs) or >= 1, got {self.max_steps}",
        )
        _check(
            self.precision in PRECISIONS, s, "precision", f"must be one of {list(PRECISIONS)}, got {self.precision!r}"
        )
        _check(
            self.checkpoint_every_epochs >= 1,
            s,
            "checkpoint_every_epochs",
            f"must be >= 1, got {self.checkpoint_every_epochs}",
        )
        _check(
            self.checkpoint_every_steps >= 0,
            s,
            "checkpoint_every_steps",
            f"must be >= 0 (0: at epoch ends only), got {self.checkpoint_every_steps}",
        )
        _check(self.batch_size >= 1, s, "batch_size", "must be >= 1")
        if self.micro_batch_size is not None:
            _check(
                1 <= self.micro_batch_size <= self.batch_size and self.batch_size % self.micro_batch_size == 0,
                s,
                "micro_batch_size",
                f"must divide batch_size={self.batch_size}, got {self.micro_batch_size}",
            )
        _check(self.num_workers >= 0, s, "num_workers", "must be >= 0")
        _check(self.weight_decay >= 0, s, "weight_decay", "must be >= 0")
        _check(0 <= self.ema_decay < 1, s, "ema_decay", f"must be in [0, 1), got {self.ema_decay}")
        _check(self.freeze_image_stages >= 0, s, "freeze_image_stages", f"must be >= 0, got {self.freeze_image_stages}")
        _check(
            self.freeze_image_stages <= IMAGE_STAGES,
            s,
            "freeze_image_stages",
            f"the image path has {IMAGE_STAGES} stages, asked for the first {self.freeze_image_stages}",
        )


BACKENDS = ("torch", "onnx")  # what runs the network when driving (control.backend)
MIXINGS = ("dynamic", "tcp", "control", "trajectory")  # control.mixing (control/mixing.py)
BETA_DECODES = ("tcp", "mean", "mean_steer")  # control.beta_decode: control.mixing.DECODE_RULES


@dataclass
class ControlConfig(ConfigSection):
    """From network outputs to throttle/steer/brake: TCP's tracker, and the mixing rule."""

    _section: ClassVar[str] = "control"
    mixing: str = "dynamic"  # "dynamic" (loss estimator, eq. 4) | "tcp" (fixed alpha with
    # the turning status) | "control" | "trajectory" (one branch)
    tcp_alpha: float = 0.3  # TCP's weight on the waypoint branch when not turning
    beta_decode: str = "tcp"  # the control branch's action: "tcp" (mode/edges) | "mean" |
    # "mean_steer" (TCP's rule on acc, the mean on steer)
    backend: str = "torch"  # "torch" | "onnx"
    onnx_path: Optional[str] = None  # relative paths are taken from the checkpoint's folder
    turn_kp: float = 0.75
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_window: int = 40
    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_window: int = 40
    aim_dist: float = 4.0
    target_fallback: bool = True  # TCP: steer at the target point in the two cases below
    angle_thresh: float = 0.3  # steer at the target point when it is within dist_thresh
    dist_thresh: float = 10.0  # and its angle differs this much from the waypoints' (TCP)
    brake_speed: float = 0.4  # brake if desired speed is below this (m/s)
    brake_ratio: float = 1.1  # brake if speed / desired speed is above this
    clip_delta: float = 0.25
    max_throttle: float = 0.75
    waypoint_dt: float = 0.5  # seconds between waypoints
    stale_after: float = 0.5  # a sensor reading older than this (s) is stale: full brake
    future_tolerance: float = 0.1  # a reading stamped more than this (s) after the tick's time
    # is a clock fault: full brake (CARLA's frame clock may place
    # a reading up to one 20 Hz frame ahead)
    min_speed: float = -1.0  # m/s: a speed reading outside [min_speed, max_speed] is a
    max_speed: float = 70.0  # sensor fault: full brake (the speedometer is signed: a car
    # rolling back on a slope reads a little below 0)
    creep_after_s: float = 0.0  # standing this long (s): creep (control/creep.py); 0: off
    creep_for_s: float = 1.5  # ... for this long (s)
    creep_throttle: float = 0.4  # ... with at least this throttle and no brake

    def validate(self) -> None:
        s = self._section
        _check(self.mixing in MIXINGS, s, "mixing", f"must be one of {MIXINGS}, got {self.mixing!r}")
        _check(self.backend in BACKENDS, s, "backend", f"must be one of {BACKENDS}, got {self.backend!r}")
        _check(
            self.beta_decode in BETA_DECODES,
            s,
            "beta_decode",
            f"must be one of {BETA_DECODES}, got {self.beta_decode!r}",
        )
        _check(0.0 <= self.tcp_alpha <= 1.0, s, "tcp_alpha", "must be in [0, 1]")
        _check(0.0 < self.max_throttle <= 1.0, s, "max_throttle", "must be in (0, 1]")
        _check(self.stale_after > 0, s, "stale_after", "must be > 0")
        _check(self.future_tolerance >= 0, s, "future_tolerance", f"must be >= 0, got {self.future_tolerance}")
        _check(
            self.min_speed <= 0 < self.max_speed,
            s,
            "min_speed",
            f"must be <= 0 < control.max_speed, got [{self.min_speed}, {self.max_speed}]",
        )
        for name in (
            "turn_kp",
            "turn_ki",
            "turn_kd",
            "speed_kp",
            "speed_ki",
            "speed_kd",
            "angle_thresh",
            "dist_thresh",
            "brake_speed",
        ):
            _check(getattr(self, name) >= 0, s, name, f"must be >= 0, got {getattr(self, name)}")
        for name in ("aim_dist", "brake_ratio", "clip_delta", "waypoint_dt"):
            _check(getattr(self, name) > 0, s, name, f"must be > 0, got {getattr(self, name)}")
        for name in ("turn_window", "speed_window"):
            _check(getattr(self, name) >= 1, s, name, f"must be >= 1, got {getattr(self, name)}")
        _check(self.creep_after_s >= 0, s, "creep_after_s", f"must be >= 0 (0: off), got {self.creep_after_s}")
        _check(self.creep_for_s > 0, s, "creep_for_s", f"must be > 0, got {self.creep_for_s}")
        _check(
            0.0 < self.creep_throttle <= self.max_throttle,
            s,
            "creep_throttle",
            f"must be in (0, control.max_throttle={self.max_throttle}], got {self.creep_throttle}",
        )


@dataclass
class AgentConfig(ConfigSection):
    """The camera rig and route planner of the closed-loop agents (CARLA and embedded sim)."""

    _section: ClassVar[str] = "agent"
    camera_x: float = -1.5  # metres, vehicle frame (x forward, y right, z up in CARLA)
    camera_y: float = 0.0
    camera_z: float = 2.0
    camera_fov: float = 100.0  # degrees, horizontal
    focus_camera: bool = False  # True: a second, narrow camera feeds the focus view
    focus_fov: float = 50.0
    jpeg_quality: int = 0  # > 0: camera images JPEG-encoded at this quality and decoded before
    # the policy sees them, as the training images were (Bench2Drive's: 20); 0: as they come
    planner_min_distance: float = 4.0  # route targets are skipped once closer than this (m)
    planner_max_distance: float = 50.0  # ... and the target is at most this far ahead (m)

    def validate(self) -> None:
        s = self._section
        _check(0 < self.camera_fov < 180, s, "camera_fov", "must be in (0, 180)")
        _check(0 < self.focus_fov < 180, s, "focus_fov", "must be in (0, 180)")
        _check(0 <= self.jpeg_quality <= 95, s, "jpeg_quality", f"must be 0 (none) to 95, got {self.jpeg_quality}")
        _check(
            0 < self.planner_min_distance < self.planner_max_distance,
            s,
            "planner_min_distance",
            "must be > 0 and < agent.planner_max_distance",
        )
