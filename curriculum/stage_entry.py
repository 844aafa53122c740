"""Entering a stage: its training envs, action mask, overrides and replay policy, and the warm
start that prepares newly unmasked actions (docs/architecture.md, "Handing gas and brake to
the agent").

A mixin of :class:`curriculum.runner.Run`; it uses the run's ``config``, ``stage``,
``stage_index``, ``agent``, ``buffer``, ``trainer`` and ``writer``.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import torch

from curriculum.config import ActorFitConfig, StageConfig
from curriculum.stage_env import HOLD_COMMAND, SpeedHolding, training_env
from tasks.rewards import weight_vector


class StageEntry:
    """Run's stage entry (``_enter_stage``) and what it calls."""

    def _enter_stage(self, resumed: bool = False) -> None:
        """Build the stage's training envs; on a fresh entry apply the stage's mask, overrides
        and replay policy (a resumed stage has them in its checkpoint already)."""
        stage = self.stage
        envs = gym.vector.SyncVectorEnv(
            [
                functools.partial(
                    training_env,
                    stage,
                    self.config.layout,
                    (self.config.seed, self.stage_index, k),
                )
                for k in range(self.config.agent.num_envs)
            ]
        )
        if resumed and self._env_rng_states:
            for env, state in zip(envs.envs, self._env_rng_states, strict=True):
                env.rng.bit_generator.state = state
        if self.trainer.envs is not None:
            self.trainer.envs.close()
        self.trainer.set_envs(envs)
        # Not state: rebuilt from the config on every entry, resumed or not.
        holds = stage.bc_reference == "speed_controller"
        self.trainer.bc_reference = self._speed_holding(stage) if holds else None
        # From the config: a stage's shaping holds in later stages, --from-stage runs included.
        self.trainer.set_reward_shaping(self.config.held(self.stage_index, "reward_shaping"))
        if not resumed:
            before = np.array(self.agent.learn_mask)
            self.agent.set_learn_mask(stage.learn_mask(self.agent.act_dim))
            # A stage's own value holds: the agent's one-off reductions (the paper's, at a
            # reward threshold) would otherwise undo it as soon as this stage's returns
            # crossed their threshold, for some seeds at the first iteration.
            if stage.exploration_noise is not None:
                self.agent.exploration_noise = stage.exploration_noise
                self.trainer.noise_reduced = True
            # Per-action exploration settings: (the stage's key, the agent's attribute).
            for key, attr in (
                ("exploration_noise_scale", "noise_scale"),
                ("exploration_noise_correlation", "noise_correlation"),
            ):
                values = getattr(stage, key)
                if values is None:
                    continue
                if len(values) != self.agent.act_dim:
                    raise ValueError(
                        f"stage {stage.name!r}: {key} has {len(values)} values for the "
                        f"agent's {self.agent.act_dim} actions"
                    )
                setattr(self.agent, attr, values)
            if stage.actor_preactivation is not None:
                self.agent.actor_preactivation = stage.actor_preactivation
            if stage.tau is not None:
                self.agent.tau = stage.tau
                self.trainer.tau_reduced = True
            # From the config, not from the stage alone: a run started here with
            # --from-stage also takes the earlier stages' overrides, which hold from theirs on.
            self.trainer.reward_offset, self.trainer.n_step = self.config.held_overrides(
                self.stage_index
            )
            self.agent.bc_alpha = stage.bc_alpha
            steer_only = stage.bc_actions == "steer"
            self.agent.bc_mask = (True,) + (not steer_only,) * (self.agent.act_dim - 1)
            self._schedule_lr()  # the warm start's critic steps below run at the stage's rate
            if stage.replay == "clear":
                self.buffer.clear()
            elif stage.replay == "relabel" and len(self.buffer):
                weights = stage.task_config(self.config.layout).resolved_weights()
                self.buffer.relabel(weight_vector(weights))
            if stage.speed_command is not None and len(self.buffer):
                # The stored pedals become the command that holds the speed: the previous
                # stage held piecewise-constant targets, so this is what a command would
                # have been but at its target changes (1 step in 200 in full.yaml).
                self.buffer.set_actions(slice(1, None), HOLD_COMMAND)
            # After the relabel: the warm start's critic steps learn this stage's reward.
            unmasked = np.array(self.agent.learn_mask) & ~before
            if stage.warm_start is not None and unmasked.any() and len(self.buffer):
                self._warm_start(stage, unmasked)
            # After it: the anchor is the policy the stage's training starts from.
            self.agent.set_bc_anchor(stage.bc_reference == "entry_policy")
            self.agent.start_actor_average(stage.actor_average, stage.average_role == "judged")
            self._entry_eval_pending = stage.evaluate_on_entry
            self.writer.add_text(
                "curriculum/events",
                f"entered stage {stage.name} ({stage.kind}); replay: {stage.replay}; "
                f"learn mask {self.agent.learn_mask}; actor held {stage.hold_actor_steps:,} steps",
                self.trainer.env_steps,
            )
        self.stage_entered = True
        if not resumed:
            self.best_score = self.last_score = None
        self.writer.add_scalar("curriculum/stage", self.stage_index, self.trainer.env_steps)

    def _warm_start(self, stage: StageConfig, unmasked: np.ndarray) -> None:
        """Fit the newly unmasked actor outputs at the stored states to the stored applied
        actions, or to the stage's speed controller at its reward's optimal speed."""
        stored = self.buffer.stored()
        target, what = stored.action, "stored applied actions"
        if stage.warm_start.target == "speed_controller":
            holding = self._speed_holding(stage)
            target = holding(stored.obs, stored.action)  # steering is not fitted (`unmasked`)
            what = f"the speed controller's gas/brake at {holding.speed:.1f} rad/s"
        loss = self._fit_actor(stored.obs, target, unmasked, stage.warm_start, "warm_start")
        self.writer.add_text(
            "curriculum/events",
            f"warm start of {stage.name}: actor outputs {unmasked.tolist()} fitted to "
            f"{what} at {len(self.buffer)} stored states, final MSE {loss:.4f}",
            self.trainer.env_steps,
        )

    def _speed_holding(self, stage: StageConfig) -> SpeedHolding:
        speed_col = self.trainer.envs.envs[0].unwrapped.obs_names.index("speed")
        return SpeedHolding(stage, self.config.layout, speed_col)

    def _fit_actor(
        self,
        obs: torch.Tensor,
        target: torch.Tensor,
        dims: np.ndarray,
        ws: ActorFitConfig,
        tag: str,
    ) -> float:
        """Regress the actor's outputs in ``dims`` onto ``target`` at ``obs``, then take
        ``ws.critic_steps`` TD3 steps on the critics alone; logs both under
        ``curriculum/<tag>_*``, returns the MSE.

        The critics learn the value of the actor just fitted: the actor is held, not masked,
        so the target actions in the learned dimensions are the fitted (target) actor's, as
        they will be once the actor trains. Masking every dimension instead would teach them
        the value of repeating the stored actions, which the fitted actor does not do."""
        loss = self.agent.imitate(obs, target, dims, ws.gradient_steps, ws.batch_size, ws.lr)
        if ws.critic_steps:
            held = self.agent.freeze_actor
            self.agent.freeze_actor = True  # TD3 then updates the critics (and targets) only
            try:
                critic = self.trainer.learn(ws.critic_steps)["critic_loss"]
            finally:
                self.agent.freeze_actor = held
            self.writer.add_scalar(f"curriculum/{tag}_critic_loss", critic, self.trainer.env_steps)
        self.writer.add_scalar(f"curriculum/{tag}_mse", loss, self.trainer.env_steps)
        return loss
