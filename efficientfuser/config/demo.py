"""What ``efficientfuser demo`` (``make demo``) runs on the embedded simulator (``demo``): the
expert drives it collects, its rounds of expert takeovers and fine-tuning, and its closed-loop
evaluation. The first training is the recipe's ``train`` section; every run of the demo saves
this section in its ``config.yaml`` with the rest."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from efficientfuser.config.sections import BACKENDS, IMAGE_STAGES
from efficientfuser.config.validation import ConfigSection, _check

OBJECTIVES = ("branch_choice", "mix_error")  # calibrate-mixing --objective (eval/calibrate.py)
CHOOSE_ON_VAL = "val"  # demo.calibration_objective: each objective tried, the one that drives
# the validation suite best kept


@dataclass
class DemoConfig(ConfigSection):
    _section: ClassVar[str] = "demo"
    episodes: int = 32  # expert drives of the training routes ...
    waiting_episodes: int = 16  # ... and in dense traffic with a timed challenger at the
    # junction, where the expert has to yield
    intervention_rounds: int = 3  # rounds of: the model drives other training routes, the
    # expert takes over where it must (HG-DAgger), the model is
    # fine-tuned on all the data; each round starts from the last
    intervention_episodes: int = 24  # training routes the model drives each round ...
    intervention_waiting: int = 8  # ... and waiting ones
    finetune_epochs: int = 1  # each round's fine-tuning (0: no rounds)
    last_finetune_epochs: int = 2  # the last round's (0: finetune_epochs); its model is driven
    intervention_weight: float = 3.0  # fine-tuning draws each takeover frame this many times an
    expert_weight: float = 0.5  # epoch, and each expert frame this many (data.weights)
    finetune_freeze: int = 0  # fine-tuning holds the image path's first N stages fixed
    # (train.freeze_image_stages): faster steps, but a wider
    # spread of the score between training seeds
    rotate_routes: bool = False  # round r drives the r-th block of training routes (other
    # traffic) instead of the same routes every round
    calibration_episodes: int = 8  # held-out expert drives of other training routes ...
    calibration_waiting: int = 4  # ... and waiting ones, where k_c and k_w of eq. 4 are
    # chosen (calibrate-mixing); 0 and 0: no calibration
    calibration_objective: str = "branch_choice"  # calibrate-mixing --objective, or "val":
    # each objective in turn, the one whose model drives val_suite best kept
    suite: str = "test-short"  # the suite the demo reports (`sim suites`)
    val_suite: str = "val-short"  # where the demo's choices are checked (never a test suite)
    val_repetitions: int = 1  # val_suite driven this many times per choice
    repetitions: int = 4  # the reported suite driven this many times, the traffic reseeded
    # each time: one repetition's 32 routes leave the score's
    # standard error at ~5 points
    backend: str = "onnx"  # what drives: the checkpoints exported beside their weights
    # to onnxruntime (several times faster a step), or torch
    workers: int = 2  # simulator processes
    route_limit: int = 0  # drive only each suite's first N routes (0: all): a quick check,
    # never a reported figure

    def validate(self) -> None:
        s = self._section
        for name in (
            "episodes",
            "waiting_episodes",
            "intervention_rounds",
            "intervention_episodes",
            "intervention_waiting",
            "finetune_epochs",
            "last_finetune_epochs",
            "calibration_episodes",
            "calibration_waiting",
            "route_limit",
        ):
            _check(getattr(self, name) >= 0, s, name, f"must be >= 0, got {getattr(self, name)}")
        for name in ("intervention_weight", "expert_weight"):
            _check(getattr(self, name) >= 0, s, name, f"must be >= 0, got {getattr(self, name)}")
        _check(self.episodes + self.waiting_episodes >= 1, s, "episodes", "the demo needs expert drives to train on")
        _check(
            0 <= self.finetune_freeze <= IMAGE_STAGES,
            s,
            "finetune_freeze",
            f"must be 0 to {IMAGE_STAGES} (the image path's stages), got {self.finetune_freeze}",
        )
        _check(self.repetitions >= 1, s, "repetitions", f"must be >= 1, got {self.repetitions}")
        _check(self.val_repetitions >= 1, s, "val_repetitions", f"must be >= 1, got {self.val_repetitions}")
        _check(
            self.calibration_objective in OBJECTIVES + (CHOOSE_ON_VAL,),
            s,
            "calibration_objective",
            f"must be one of {OBJECTIVES + (CHOOSE_ON_VAL,)}, got {self.calibration_objective!r}",
        )
        _check(self.backend in BACKENDS, s, "backend", f"must be one of {BACKENDS}, got {self.backend!r}")
        _check(self.workers >= 1, s, "workers", f"must be >= 1, got {self.workers}")
