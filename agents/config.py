"""TD3 hyperparameters; defaults are the paper's (docs/reference.md, "TD3 as the authors ran it").

Every field's docstring is also its Pydantic description (``use_attribute_docstrings``), so
``TD3Config.model_json_schema()`` and error messages carry the units.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeFloat,
    PositiveInt,
    field_validator,
    model_validator,
)

from tasks.rewards import weight_vector


class _Strict(BaseModel):
    model_config = ConfigDict(
        extra="forbid", validate_assignment=True, use_attribute_docstrings=True
    )


class NoiseReduction(_Strict):
    """Step reduction of the exploration noise once training reward is high enough."""

    reward_threshold: float = 14_000.0
    """Iteration's average episode reward (summed over an episode) that triggers the reduction."""
    value: float = Field(0.005, ge=0.0)
    """New exploration noise std, in units of half the action range."""


class TauReduction(_Strict):
    """Step reduction of the target-network update rate once training reward is high enough."""

    reward_threshold: float = 18_000.0
    """Iteration's average episode reward (summed over an episode) that triggers the reduction."""
    min_steps: int = Field(20_000, ge=0)
    """Environment steps (summed over all envs) that must have passed before it can trigger."""
    value: float = Field(0.00075, gt=0.0, le=1.0)
    """New soft-update rate tau (fraction of the online weights mixed in per update)."""


class TD3Config(_Strict):
    """TD3 as the authors ran it. All noise values are in units of half the action range."""

    actor_hidden: tuple[PositiveInt, ...] = Field((100, 100), min_length=1)
    """Actor hidden layer widths (units per layer), ReLU between, tanh output."""
    critic_hidden: tuple[PositiveInt, ...] = Field((100, 100), min_length=1)
    """Hidden layer widths (units per layer) of each of the twin critics, ReLU, linear output."""
    actor_lr: float = Field(3e-4, gt=0.0)
    """Adam learning rate of the actor (per gradient step)."""
    critic_lr: float = Field(3e-4, gt=0.0)
    """Adam learning rate of both critics (per gradient step)."""
    gamma: float = Field(0.99, gt=0.0, le=1.0)
    """Discount factor per environment step (dimensionless)."""
    n_step: PositiveInt = 1
    """Environment steps each critic target sums before it bootstraps (n-step TD, as in
    Rainbow and D4PG, without off-policy correction); fewer where the episode ends or its next
    steps are not collected yet. 1 = the paper. Steering shows in the reward only after the
    heading has moved the car: with one step, that passes through many bootstrapped targets.
    A curriculum stage can override it (LearnerSettings)."""
    policy_noise: float = Field(0.1, ge=0.0)
    """Std of the target policy smoothing noise, in units of half the action range."""
    noise_clip: float = Field(0.25, ge=0.0)
    """Clip of the target policy smoothing noise, in units of half the action range."""
    policy_delay: PositiveInt = 2
    """Critic updates per actor (and target network) update."""
    batch_size: PositiveInt = 256
    """Transitions per gradient step."""
    tau: float = Field(0.001, gt=0.0, le=1.0)
    """Soft target update rate: target <- (1 - tau) * target + tau * online, per actor update."""
    exploration_noise: float = Field(0.01, ge=0.0)
    """Std of the Gaussian exploration noise, in units of half the action range."""
    warmup_steps: int = Field(1000, ge=0)
    """Environment steps (summed over all envs) of uniform random actions before the actor acts."""
    buffer_size: PositiveInt = 10_000
    """Replay buffer capacity, in transitions."""
    num_envs: PositiveInt = 3
    """Parallel environments, each with its own seed."""
    schedule: Literal["iteration", "per_step"] = "iteration"
    """'iteration': collect until every env finished at least one episode, then train
    max(collected transitions, min_gradient_steps) gradient steps (the paper's way).
    'per_step': train utd_ratio gradient steps per environment step (per env)."""
    min_gradient_steps: int = Field(500, ge=0)
    """Fewest gradient steps of one 'iteration' (the paper's "standardised training iterations")."""
    utd_ratio: float = Field(1.0, gt=0.0)
    """Gradient steps per collected transition under the 'per_step' schedule."""
    noise_reduction: NoiseReduction | None = Field(default_factory=NoiseReduction)
    """Exploration-noise step reduction; None disables it."""
    tau_reduction: TauReduction | None = Field(default_factory=TauReduction)
    """Tau step reduction; None disables it."""
    actor_preactivation: float = Field(0.0, ge=0.0)
    """Weight of the mean squared pre-tanh activation of the learned outputs in the actor's
    loss (rlkit's DDPG ``policy_pre_activation_weight``). Once the tanh saturates its slope,
    and with it the critics' gradient, vanishes, and nothing brings the actor back (at sampled
    speeds an actor steered the same way for 9,000 steps so: docs/experiments.md, 2026-12-17,
    "Sampled speeds: a saturated actor, and n-step targets"). The term keeps a gradient that
    pulls the pre-activation back; Adam's normalisation lets a small weight act where the
    critics' gradient is gone. 0 = the paper."""
    mirror_fraction: float = Field(0.0, ge=0.0, le=1.0)
    """Fraction of every sampled batch replaced by its mirror image (steering, CTE and heading
    signs flipped, reward unchanged) when the task supplies mirror signs. 0 = the paper. The
    car and reward are left/right symmetric but CarRacing's tracks run anticlockwise, so the
    data are not: this balances them. It did not clearly remove the steering bias of trained
    actors at zero CTE (docs/experiments_archive.md, 2026-12-13, "The reward offset, and the first
    precision probes")."""
    mirror_symmetry: Literal["none", "actor", "actor_critic"] = "none"
    """Make the networks exactly left/right symmetric under the task's mirror signs
    (agents/symmetric.py): "actor" makes the steering an odd function of the observation, so
    the policy steers straight on the centre line; "actor_critic" also makes both critics
    invariant (worse than "actor" alone: docs/experiments_archive.md, 2026-12-13, "The reward
    offset, and the first precision probes"). "none" = the paper's plain MLPs."""
    reward_offset: float = 0.0
    """Subtracted from every reward before the critics see it (0 = the paper), then scaled by
    reward_scale. The paper's reward pays +10 a step on the road, so a good policy is worth
    ~1000 and, with tau = 0.001, the critic spends the whole budget climbing towards that
    constant; with reward_offset 10 it learns the differences between actions from the
    start. A terminated transition's target also carries the offset stream the episode no
    longer earns, -gamma^m * offset * reward_scale / (1 - gamma), so every value moves by the
    same constant and the optimal policy is the unshaped one (needs gamma < 1). Replay keeps
    the environment's rewards; logs and evaluation stay in the paper's reward units."""
    reward_shaping: dict[str, float] = Field(default_factory=dict)
    """Weights of named reward terms (tasks.rewards.TERM_NAMES) added to the reward the critics
    see, computed from each stored transition's raw terms; {} = the paper. Training only:
    the environment's reward, the logs, evaluation and promotion criteria stay unshaped.
    ``{centre_abs: 1}`` pays 1 a step per unit of |cte_n| (-|cte|/7): 16x the paper's
    centre term at a 0.45-unit offset, where that term (-cte_n^2) is too small a signal for
    the critics to resolve. The off_road term's raw value is -1000, so ``{off_road: -0.32}``
    shows the critics a 680 penalty: with reward_offset's terminal value (323 at offset 10,
    gamma 0.97) leaving the road then costs them ~1010, as before that value was added, and
    that shallower cliff steered more precisely (docs/experiments.md, 2026-12-16, "The
    learner's fixes before and after, and the critics' off-road penalty")."""
    lr_final_fraction: float = Field(1.0, gt=0.0, le=1.0)
    """Where both learning rates end, as a fraction of actor_lr and critic_lr: they fall
    linearly over each curriculum stage's max_steps and restart on the next stage's entry.
    1 = constant (the paper). A curriculum stage can override it (LearnerSettings)."""
    reward_scale: float = Field(1.0, gt=0.0)
    """Factor applied to rewards (after reward_offset) before the critics see them (1 = the
    paper). It leaves the optimal policy unchanged."""
    device: str = "cpu"
    """Torch device of networks and replay buffer, e.g. 'cpu' or 'cuda:0'."""

    @field_validator("device")
    @classmethod
    def _valid_device(cls, v: str) -> str:
        try:
            torch.device(v)
        except RuntimeError as e:
            raise ValueError(f"not a torch device string: {v!r} ({e})") from None
        return v

    @field_validator("reward_shaping")
    @classmethod
    def _known_terms(cls, v: dict[str, float]) -> dict[str, float]:
        weight_vector(v)  # raises ValueError naming unknown terms
        return v

    @model_validator(mode="after")
    def _batch_fits_buffer(self) -> TD3Config:
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"batch_size ({self.batch_size}) exceeds buffer_size ({self.buffer_size})"
            )
        if self.reward_offset != 0.0 and self.gamma >= 1.0:
            raise ValueError(
                "reward_offset needs gamma < 1: a terminal state's target carries the "
                "offset stream's value, offset / (1 - gamma)"
            )
        return self


class LearnerSettings(_Strict):
    """Settings of the agent a curriculum stage may change (``stages[].learner``); each is in
    force from the stage that sets it on, until a later stage sets it again. None: the one in
    force, the earlier stages' or the agent's own (``RunConfig.learner_settings``)."""

    exploration_noise: float | None = Field(None, ge=0.0)
    """The exploration noise's std (TD3Config.exploration_noise); the agent's noise_reduction
    no longer applies after it."""
    exploration_noise_scale: tuple[NonNegativeFloat, ...] | None = None
    """Per action [steer, gas, brake], the multiple of the exploration noise the agent explores
    with (e.g. [1, 3, 3]: gas and brake three times the steering's). All ones until a stage
    sets it."""
    exploration_noise_correlation: tuple[NonNegativeFloat, ...] | None = None
    """Per action [steer, gas, brake], the step-to-step correlation rho in [0, 1) of the
    exploration noise: rho > 0 makes it an Ornstein-Uhlenbeck process of the same std that
    wanders for about 1 / (1 - rho) steps (e.g. [0, 0.98, 0.98]: speed commands explore a
    second at a time, the steering step by step). All zeros, independent draws, until a stage
    sets it."""
    tau: float | None = Field(None, gt=0.0, le=1.0)
    """The target networks' update rate (TD3Config.tau); the agent's tau_reduction no longer
    applies after it."""
    lr_final_fraction: float | None = Field(None, gt=0.0, le=1.0)
    """Where both learning rates end, as a fraction of their start, falling linearly over each
    stage's max_steps (TD3Config.lr_final_fraction)."""
    actor_preactivation: float | None = Field(None, ge=0.0)
    """The weight of the actor's pre-tanh penalty (TD3Config.actor_preactivation)."""
    reward_offset: float | None = None
    """Subtracted from every reward before the critics see it (TD3Config.reward_offset): a
    stage whose reward adds terms (gas/brake, speed) has another per-step scale."""
    n_step: PositiveInt | None = None
    """Environment steps each critic target sums before it bootstraps (TD3Config.n_step)."""
    reward_shaping: dict[str, float] | None = None
    """The named reward terms the critics also learn, which evaluation never sees
    (TD3Config.reward_shaping); replaces the one in force as a whole."""

    @field_validator("reward_shaping")
    @classmethod
    def _known_terms(cls, v: dict[str, float] | None) -> dict[str, float] | None:
        if v is not None:
            weight_vector(v)  # raises ValueError naming unknown terms
        return v

    @field_validator("exploration_noise_scale")
    @classmethod
    def _one_scale_per_action(cls, v: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if v is not None and len(v) not in (1, 3):
            raise ValueError(
                "exploration_noise_scale gives one multiple per action: 3 for [steer, gas, "
                f"brake] (1 for steering alone), got {list(v)}"
            )
        return v

    @field_validator("exploration_noise_correlation")
    @classmethod
    def _one_correlation_per_action(cls, v: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if v is not None and (len(v) not in (1, 3) or max(v) >= 1):
            raise ValueError(
                "exploration_noise_correlation gives one correlation in [0, 1) per action: 3 "
                f"for [steer, gas, brake] (1 for steering alone), got {list(v)}"
            )
        return v


class TD3BCConfig(_Strict):
    """TD3+BC (Fujimoto & Gu, 2021): the actor minimises -alpha * Q / mean|Q| + (pi(s) - a)^2
    over the learned action dimensions, a being a reference action (the replay buffer's by
    default), so the policy improves on the data the critics know rather than running to
    actions they have never seen."""

    alpha: float = Field(gt=0.0)
    """Weight of the normalised Q term; smaller alpha keeps the actor closer to the reference
    (the paper proposing it uses 2.5)."""
    actions: Literal["learned", "steer"] = "learned"
    """Which actions the (pi - a)^2 term pulls towards the reference: every learned one, or the
    steering alone, so gas and brake answer to the critics only (with speed_command, whose
    commands cannot run the car away)."""
