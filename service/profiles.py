"""Named presets of the one run configuration: ``tiny`` (tests), ``quick`` (CPU demo),
``bench`` (the benchmark world of the study), ``paper``.

Every figure of the method (docs/design.md §6) is a field here, so a profile is the whole
experiment: world, camera, flight, model, selection and training. Profiles can be
overridden field by field from the CLI or from a YAML/TOML file (:func:`load_profile`).

A profile may carry two training budgets, named ``full`` and ``fast`` (the setting
``training_budget``; :func:`with_budget`): the choice is a name, never a measurement, so the
same command trains the same budgets on any machine at any load.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field

from service.core.settings import ProfileName, Settings, TrainingBudget


class Profile(BaseModel):
    """One experiment's configuration."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    # World (synthetic orthomosaic; one cell = one image pixel at the camera's ground resolution)
    world_size_px: int = Field(gt=0)
    resolution_m: float = Field(gt=0)
    world_seed: int = 7
    source_seed: int = 1007
    # The world's look, and the pretraining set's: nadir crops of the `source` style in the
    # area's classes, or oblique views of it in a street taxonomy of its own (the head is
    # re-initialised, as the paper's Cityscapes start for Potsdam).
    world_style: Literal["target", "bench"] = "target"
    pretraining_view: Literal["nadir", "oblique"] = "nadir"
    # Camera and flight
    camera_px: int = Field(gt=0)
    half_fov_deg: float = Field(default=45.0, gt=0, lt=90)
    v_max: float = Field(default=2.0, gt=0)
    a_max: float = Field(default=2.0, gt=0)
    budget_s: float = Field(gt=0)
    capture_spacing_m: float = Field(default=20.0, gt=0)
    planner: Literal["frontier", "coverage", "random"] = "frontier"
    # Coverage baseline: lane spacings cycled over missions, orientation alternating (the
    # authors' 30 / 50 / 70 m under a 60 m footprint); None: those fractions of the footprint.
    coverage_lane_spacings_m: tuple[float, ...] | None = None
    step_px: int = Field(default=100, gt=0)
    c_u: float = Field(default=0.2, ge=0)
    missions: int = Field(gt=0)
    # Model and inference
    model_width: Literal["full", "lite", "tiny"]
    dropout_p: float = Field(default=0.5, ge=0, lt=1)
    mc_samples: int = Field(gt=0)
    # Label selection (Eq. 4) and pseudo labels
    human_strategy: str = "impurity_random"
    pseudo_strategy: str = "uncertainty_random"
    alpha_per_400: int = Field(default=1000, gt=0)
    beta: float = Field(default=0.05, gt=0, le=1)
    # Training (Eq. 3)
    batch_size: int = Field(default=8, gt=0)
    max_epochs: int = Field(gt=0)
    min_epochs: int = Field(default=1, ge=0)
    patience: int = Field(default=5, ge=0)
    lr: float = Field(default=1e-3, gt=0)  # the one-cycle maximum
    # One-cycle start and end (None: torch's lr / 25 and that / 1e4) and rising epochs (None:
    # 30 % of max_epochs); early stopping never counts or fires before the rise ends.
    lr_initial: float | None = Field(default=None, gt=0)
    lr_final: float | None = Field(default=None, gt=0)
    warmup_epochs: int | None = Field(default=None, gt=0)
    epoch_over: Literal["human", "longer"] = "human"  # "longer": of the human / pseudo loaders
    loss: Literal["eq3", "joint"] = "eq3"  # Eq. 3 as written, or the reference's joint mean
    image_width_px: int | None = Field(default=None, gt=0)  # resize images for training/eval
    test_mc_samples: int = Field(default=0, ge=0)  # test predictions: 0 deterministic, else MC
    val_smoothing: int = Field(default=1, gt=0)  # select on the mean of the last k val mIoUs
    pretrain_steps: int = Field(gt=0)  # the cap; pretraining stops earlier on its plateau
    pretrain_lr: float = Field(default=2e-3, gt=0)
    # Pretraining validates on the dataset's val crops every pretrain_eval_every steps (0: once
    # an epoch) and stops after pretrain_patience validations without a gain of the (smoothed,
    # val_smoothing) val mIoU, never before pretrain_min_steps nor the one-cycle rise (30 %).
    pretrain_eval_every: int = Field(default=0, ge=0)
    pretrain_patience: int = Field(default=10_000, gt=0)
    pretrain_min_steps: int = Field(default=0, ge=0)
    # The `fast` training budget (with_budget): this share of pretrain_steps, max_epochs and
    # patience; None: the profile has one budget, which both names train.
    fast_share: float | None = Field(default=None, gt=0, le=1)
    # Evaluation set, sampled at mission altitude
    eval_test_images: int = Field(gt=0)
    eval_val_images: int = Field(gt=0)

    @property
    def altitude_m(self) -> float:
        """Altitude at which one image pixel is one map cell."""
        side_m = self.camera_px * self.resolution_m
        return side_m / (2.0 * math.tan(math.radians(self.half_fov_deg)))

    @property
    def alpha(self) -> int:
        """α scaled with image area (1000 per 400² image in the paper)."""
        return max(1, round(self.alpha_per_400 * (self.camera_px / 400) ** 2))


PROFILES: dict[str, Profile] = {
    "tiny": Profile(
        name="tiny",
        world_size_px=192,
        resolution_m=0.6,
        camera_px=48,
        budget_s=150.0,
        capture_spacing_m=12.0,
        coverage_lane_spacings_m=(14.4, 24.0, 33.6),  # the paper's, scaled to 28.8 m
        step_px=24,
        missions=2,
        model_width="tiny",
        mc_samples=2,
        max_epochs=3,
        patience=2,
        pretrain_steps=20,
        eval_test_images=2,
        eval_val_images=1,
        batch_size=4,
        world_seed=3,
        source_seed=1003,
    ),
    "quick": Profile(
        name="quick",
        world_size_px=1200,
        resolution_m=0.3,
        camera_px=160,
        budget_s=700.0,
        coverage_lane_spacings_m=(24.0, 40.0, 56.0),  # the paper's, scaled to 48 m
        step_px=60,
        missions=3,
        model_width="lite",
        # p = 0.5 in every block (the paper's) keeps the lite network from learning within
        # a CPU budget: 0.19 vs 0.38 mIoU after 600 steps (benchmarks/world_learnability.py).
        dropout_p=0.1,
        mc_samples=8,
        max_epochs=25,
        patience=6,
        pretrain_steps=1200,
        pretrain_lr=5e-3,
        # Validate every 50 steps (16 val crops: ~1 % of the steps' cost), stop after 6
        # validations (300 steps) without a gain of the 3-validation mean, never before 200.
        pretrain_eval_every=50,
        pretrain_patience=6,
        pretrain_min_steps=200,
        # The `fast` budget (the demo's default) is 3/8 of these: in an emulation of the
        # README's slow machine (2 x 53 fp32 GFLOP/s, no bf16; benchmarks/slow_machine.py,
        # quiet) the full budgets took 14.9 min, half of them 10.5 min and 3/8 of them
        # 8.8 min, against the demo's 10. Studies train the full budgets.
        fast_share=0.375,
        # A ±1 point bootstrap interval of the test mIoU takes about 400 test images at
        # mIoU 0.42 (about 90 at 0.20; benchmarks/eval_ci.py); selecting on one epoch of 8 val
        # images picks lucky spikes.
        eval_test_images=400,
        eval_val_images=16,
        val_smoothing=3,
    ),
    # The benchmark world (docs/study.md): the quick model and images over the harder
    # `bench` world, pretrained zero-shot on oblique views in another taxonomy, ten missions
    # as the paper flies over an area they do not exhaust (720 m square against a 48 m
    # footprint), one training budget sized so one campaign takes about 15 minutes.
    "bench": Profile(
        name="bench",
        world_size_px=2400,
        resolution_m=0.3,
        world_seed=21,
        source_seed=1021,
        world_style="bench",
        pretraining_view="oblique",
        camera_px=160,
        budget_s=500.0,
        coverage_lane_spacings_m=(24.0, 40.0, 56.0),
        step_px=60,
        missions=10,
        model_width="lite",
        dropout_p=0.1,
        mc_samples=8,
        # Re-training: the label-binding proxy's budget (benchmarks/label_binding.py), 1.5x
        # the epochs of 20 at lr 0.001 that left dense at 33 % after mission 9 on world 21.
        lr=4e-3,
        max_epochs=30,
        patience=8,
        pretrain_steps=1200,
        pretrain_lr=5e-3,
        pretrain_eval_every=50,
        pretrain_patience=6,
        pretrain_min_steps=200,
        eval_test_images=400,
        eval_val_images=16,
        val_smoothing=3,
    ),
    "paper": Profile(
        name="paper",
        world_size_px=6000,
        resolution_m=0.15,
        camera_px=400,
        budget_s=1800.0,
        coverage_lane_spacings_m=(30.0, 50.0, 70.0),
        step_px=100,
        missions=10,
        model_width="full",
        mc_samples=50,
        # The authors' Bayesian-ERFNet Potsdam configuration.
        max_epochs=100,
        patience=100,
        lr=0.05,
        lr_initial=1e-5,
        lr_final=1e-4,
        warmup_epochs=20,
        epoch_over="longer",
        image_width_px=344,
        test_mc_samples=50,
        pretrain_steps=20_000,
        eval_test_images=100,
        eval_val_images=30,
    ),
}


def load_profile(
    name: ProfileName | str, *, file: Path | None = None, overrides: dict[str, Any] | None = None
) -> Profile:
    """A named preset, updated from a YAML/TOML file and then from explicit overrides."""
    if name not in PROFILES:
        raise ValueError(f"Profile {name!r} is unknown; choose one of {sorted(PROFILES)}.")
    values: dict[str, Any] = PROFILES[name].model_dump()
    if file is not None:
        text = file.read_text()
        loaded = tomllib.loads(text) if file.suffix == ".toml" else yaml.safe_load(text)
        if not isinstance(loaded, dict):
            raise ValueError(f"Config file {file} must hold a mapping of profile fields.")
        values.update(loaded)
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return Profile.model_validate(values)


def with_budget(profile: Profile, budget: TrainingBudget | str) -> Profile:
    """The profile as a run trains it under the named training budget: ``full`` its budgets,
    ``fast`` ``fast_share`` of the dominant ones (pretraining step cap, re-training epochs
    and patience), their floors kept; the world, α, β and the method untouched. The result
    has one budget (``fast_share`` None), so naming a budget again changes nothing."""
    budget = TrainingBudget(budget)
    share = profile.fast_share
    one = profile.model_copy(update={"fast_share": None})
    if budget is TrainingBudget.full or share is None or share >= 1.0:
        return one
    # The share, within its floors, and never above the full budget.
    steps = max(1, profile.pretrain_min_steps, round(profile.pretrain_steps * share))
    epochs = max(1, profile.min_epochs, round(profile.max_epochs * share))
    return one.model_copy(
        update={
            "pretrain_steps": min(profile.pretrain_steps, steps),
            "max_epochs": min(profile.max_epochs, epochs),
            "patience": min(profile.patience, max(2, round(profile.patience * share))),
        }
    )


def budget_summary(profile: Profile, budget: TrainingBudget | str) -> dict[str, Any]:
    """What a job records of its training budget: the name and the caps it resolved to."""
    return {
        "name": str(TrainingBudget(budget)),
        "pretrain_steps": profile.pretrain_steps,
        "max_epochs": profile.max_epochs,
        "patience": profile.patience,
    }


def settings_profile(settings: Settings) -> Profile:
    """The profile a service or job runs with: the preset, updated from its file, under the
    setting ``training_budget``."""
    profile = load_profile(settings.profile, file=settings.profile_file)
    return with_budget(profile, settings.training_budget)
