"""Structured schema of the primary config: the keys each section may have and their types.

`conf/config.yaml` names `spvt_schema` first in its defaults list, so Hydra merges every YAML
file, preset and command-line override onto these dataclasses: a key that is not declared here
(a typo in a YAML file as much as `loss.lambda_perff=1` on the command line) fails at compose
time with a message naming it, and a value of the wrong type (`train.epochs=abc`) too.

The defaults live once, in the YAML files (with their comments); the schema carries types only
(`MISSING`), so there is no second copy to drift. Groups whose keys differ between options
(`task`, `generator`, `bounds`, `trainer`, `logger`) are typed `Any` here; Hydra's struct mode
still rejects an override of a key their option lacks, `make_task` passes a task's `params` as
keyword arguments (an unknown one is a TypeError naming it), and `tests/test_config_schema.py`
holds every key of every file in `conf/` to the code or interpolation that reads it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

SCHEMA_NAME = "spvt_schema"

# OmegaConf reads these annotations at run time: `Optional[...]` rather than `X | None`
# (omegaconf 2.3 does not parse PEP 604 unions).
# ruff: noqa: UP045


@dataclass
class DataSchema:
    source: str = MISSING
    n: int = MISSING
    path: Optional[str] = MISSING
    batch: int = MISSING
    preview_states: int = MISSING
    preview_omegas: int = MISSING
    progress: bool = MISSING


@dataclass
class TrainSchema:
    epochs: int = MISSING
    batch_size: int = MISSING
    batches_per_epoch: Optional[int] = MISSING
    total_steps: int = MISSING
    frames_per_batch: int = MISSING
    ppo_epochs: int = MISSING
    minibatch_size: int = MISSING
    safety_batch_size: int = MISSING
    resume: Any = MISSING  # false | true | a checkpoint path
    spv: bool = MISSING
    spv_seed: int = MISSING
    holdout: int = MISSING
    init: Optional[str] = MISSING
    stop_after: Optional[int] = MISSING
    threads: Optional[int] = MISSING
    progress: bool = MISSING


@dataclass
class BoundOptionsSchema:
    crown_max_neurons: Optional[int] = MISSING
    intersect_intermediate: bool = MISSING
    smooth_s_shaped: bool = MISSING


@dataclass
class LossSchema:
    bounds: str = MISSING
    lambda_perf: float = MISSING
    lambda_safety: float = MISSING
    perf_target: str = MISSING
    perf_images: str = MISSING
    bound_options: BoundOptionsSchema = field(default_factory=BoundOptionsSchema)
    skip_saturated: bool = MISSING
    coupled_step: bool = MISSING
    project_latent: bool = MISSING


@dataclass
class AdaptiveSchema:
    enabled: bool = MISSING
    s0_size: int = MISSING
    capacity: int = MISSING
    alpha: float = MISSING
    p: float = MISSING
    p_step: float = MISSING
    p_min: float = MISSING
    p_max: float = MISSING
    perf_target: float = MISSING
    perf_floor: float = MISSING
    warmup_epochs: int = MISSING
    hard_fraction: float = MISSING


@dataclass
class FalsifySchema:
    enabled: bool = MISSING
    samples: int = MISSING
    pgd_steps: int = MISSING
    step_size: float = MISSING
    pgd_fraction: float = MISSING
    search_dtype: str = MISSING
    chunk_size: int = MISSING


@dataclass
class VerifySchema:
    n: int = MISSING
    k_max: int = MISSING
    delta: float = MISSING
    initial_states: Optional[str] = MISSING
    controllers: Any = MISSING  # [anchor, name:path, path]
    generator: Optional[str] = MISSING
    image_eps: Any = MISSING  # a number or "auto"
    coupled_step: bool = MISSING
    split_widths: Any = MISSING  # null or [width | null per state variable]
    max_pieces: int = MISSING
    skip_decided: bool = MISSING
    skip_saturated: Optional[bool] = MISSING  # null: on unless split_widths is set
    dtype: str = MISSING
    chunk_size: int = MISSING
    seed: int = MISSING
    progress: bool = MISSING
    threads: Optional[int] = MISSING
    workers: Any = MISSING  # "auto" or a count
    falsify: FalsifySchema = field(default_factory=FalsifySchema)


@dataclass
class GANSchema:
    epochs: int = MISSING
    min_steps: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    lr_min: float = MISSING
    beta1: float = MISSING
    beta2: float = MISSING
    l1_weight: float = MISSING
    adv_weight: float = MISSING
    ortho_weight: float = MISSING
    latent_reg_weight: float = MISSING
    latent_range_weight: float = MISSING
    prior_weight: float = MISSING
    prior_projections: int = MISSING
    loss: str = MISSING
    reconstruction: str = MISSING
    disc_channels: int = MISSING
    disc_hidden: int = MISSING
    heldout_fraction: float = MISSING
    max_train: Optional[int] = MISSING
    finetune_from: Optional[str] = MISSING
    preview_states: int = MISSING
    preview_samples: int = MISSING
    threads: Optional[int] = MISSING
    progress: bool = MISSING


@dataclass
class InvertSchema:
    latent_dims: Any = MISSING  # null or a list of latent sizes
    restarts: int = MISSING
    steps: int = MISSING
    lr: float = MISSING
    encoder_init: bool = MISSING
    max_images: Optional[int] = MISSING
    chunk: int = MISSING
    threads: Optional[int] = MISSING
    progress: bool = MISSING


@dataclass
class EnvSchema:
    obs: str = MISSING


@dataclass
class PretrainPPOSchema:
    obs: str = MISSING
    init: str = MISSING
    num_envs: int = MISSING
    lr: float = MISSING
    warmup_frames: int = MISSING
    frames_per_batch: int = MISSING
    minibatch_size: int = MISSING
    epochs: int = MISSING
    total_frames: int = MISSING
    clip_epsilon: float = MISSING
    gae_lambda: float = MISSING
    gamma: float = MISSING
    entropy_coeff: float = MISSING
    critic_coeff: float = MISSING
    init_scale: float = MISSING
    max_grad_norm: float = MISSING
    critic_hidden: list[int] = MISSING


@dataclass
class PretrainSchema:
    method: str = MISSING
    n: int = MISSING
    epochs: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    weight_decay: float = MISSING
    val_fraction: float = MISSING
    finetune_from: Optional[str] = MISSING
    project_latent: bool = MISSING
    latent_width_weight: float = MISSING
    rollout_episodes: int = MISSING
    rollout_steps: int = MISSING
    threads: Optional[int] = MISSING
    progress: bool = MISSING
    ppo: PretrainPPOSchema = field(default_factory=PretrainPPOSchema)


@dataclass
class EvaluateSchema:
    episodes: int = MISSING
    steps: int = MISSING
    seed_offset: int = MISSING
    obs: str = MISSING
    examples: int = MISSING
    controllers: Any = MISSING
    progress: bool = MISSING


@dataclass
class PipelineSchema:
    invert: bool = MISSING


@dataclass
class CompareSchema:
    methods: Any = MISSING  # {name: [override, ...]}: the methods compared with the anchor
    only: Optional[list[str]] = MISSING  # run these of `methods` (None: all)
    table_ks: list[int] = MISSING


@dataclass
class ControllerSchema:
    kind: str = MISSING
    hidden: list[int] = MISSING
    batchnorm: bool = MISSING


@dataclass
class CurriculumSchema:
    enabled: bool = MISSING
    k_start: int = MISSING
    k_end: int = MISSING
    k_step: int = MISSING
    ramp_fraction: float = MISSING
    schedule: Any = MISSING  # null or [[first_epoch, K], ...]


@dataclass
class SPVTConfig:
    """The primary config (`conf/config.yaml` and its groups)."""

    seed: int = MISSING
    device: str = MISSING
    home: str = MISSING
    controllers: Any = MISSING
    preset_name: str = MISSING
    data: DataSchema = field(default_factory=DataSchema)
    train: TrainSchema = field(default_factory=TrainSchema)
    loss: LossSchema = field(default_factory=LossSchema)
    adaptive: AdaptiveSchema = field(default_factory=AdaptiveSchema)
    verify: VerifySchema = field(default_factory=VerifySchema)
    gan: GANSchema = field(default_factory=GANSchema)
    invert: InvertSchema = field(default_factory=InvertSchema)
    env: EnvSchema = field(default_factory=EnvSchema)
    pretrain: PretrainSchema = field(default_factory=PretrainSchema)
    evaluate: EvaluateSchema = field(default_factory=EvaluateSchema)
    pipeline: PipelineSchema = field(default_factory=PipelineSchema)
    compare: CompareSchema = field(default_factory=CompareSchema)
    controller: ControllerSchema = field(default_factory=ControllerSchema)
    curriculum: CurriculumSchema = field(default_factory=CurriculumSchema)
    # groups whose options carry different keys (checked where they are built)
    task: Any = MISSING
    generator: Any = MISSING
    bounds: Any = MISSING
    trainer: Any = MISSING
    logger: Any = MISSING


def register_schema() -> None:
    """Store the schema in Hydra's ConfigStore (idempotent) under `SCHEMA_NAME`."""
    ConfigStore.instance().store(name=SCHEMA_NAME, node=SPVTConfig)


def validate(cfg: DictConfig) -> None:
    """Check the whole composed tree against the schema once more, at the entry point.

    Hydra already merged the files onto the schema; this catches keys added afterwards (a
    `+section.key=...` override, `OmegaConf.update` on a copy with struct mode off), with a
    message naming the key. Resolves nothing (interpolations stay as they are).
    """
    plain = OmegaConf.to_container(cfg, resolve=False)
    plain.pop("hydra", None)
    try:
        OmegaConf.merge(OmegaConf.structured(SPVTConfig), plain)
    except (ConfigKeyError, ValidationError) as err:
        key = getattr(err, "full_key", None) or "?"
        raise ValueError(f"config key {key!r}: {str(err).splitlines()[0]}") from None
