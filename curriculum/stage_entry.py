"""Entering a stage: its training envs, action mask, overrides and replay policy, and the warm
start that prepares newly unmasked actions (docs/architecture.md, "Handing gas and brake to
the agent").

A collaborator of :class:`curriculum.runner.Run`, which calls :meth:`StageEntry.enter` at the
start of each stage and of each resume.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from curriculum.config import ActorFitConfig, StageConfig
from curriculum.stage_env import HOLD_COMMAND, SpeedHolding, training_env
from tasks.rewards import weight_vector


class StageEntry:
    """Enters the run's current stage (:meth:`enter`); ``run`` is the :class:`Run` whose
    ``config``, ``stage``, ``stage_index``, ``agent``, ``buffer``, ``trainer``, ``logger`` and
    ``selection`` it uses."""

    def __init__(self, run: Any) -> None:
        self.run = run

    def enter(self, resumed: bool = False) -> None:
        """Build the stage's training envs; on a fresh entry apply the stage's mask, overrides
        and replay policy (a resumed stage has them in its checkpoint already)."""
        run = self.run
        stage = run.stage
        envs = gym.vector.SyncVectorEnv(
            [
                functools.partial(
                    training_env,
                    stage,
                    run.config.layout,
                    (run.config.seed, run.stage_index, k),
                )
                for k in range(run.config.agent.num_envs)
            ]
        )
        if resumed and run.resumed_env_rngs:
            for env, state in zip(envs.envs, run.resumed_env_rngs, strict=True):
                env.rng.bit_generator.state = state
        if run.trainer.envs is not None:
            run.trainer.envs.close()
        run.trainer.set_envs(envs)
        # Not state: rebuilt from the config on every entry, resumed or not.
        holds = stage.bc_reference == "speed_controller"
        run.trainer.bc_reference = self._speed_holding(stage) if holds else None
        # From the config: a stage's shaping holds in later stages, --from-stage runs included.
        run.trainer.set_reward_shaping(run.config.held(run.stage_index, "reward_shaping"))
        if not resumed:
            before = np.array(run.agent.learn_mask)
            run.agent.set_learn_mask(stage.learn_mask(run.agent.act_dim))
            # A stage's own value holds: the agent's one-off reductions (the paper's, at a
            # reward threshold) would otherwise undo it as soon as this stage's returns
            # crossed their threshold, for some seeds at the first iteration.
            if stage.exploration_noise is not None:
                run.agent.exploration_noise = stage.exploration_noise
                run.trainer.noise_reduced = True
            # Per-action exploration settings: (the stage's key, the agent's attribute).
            for key, attr in (
                ("exploration_noise_scale", "noise_scale"),
                ("exploration_noise_correlation", "noise_correlation"),
            ):
                values = getattr(stage, key)
                if values is None:
                    continue
                if len(values) != run.agent.act_dim:
                    raise ValueError(
                        f"stage {stage.name!r}: {key} has {len(values)} values for the "
                        f"agent's {run.agent.act_dim} actions"
                    )
                setattr(run.agent, attr, values)
            if stage.actor_preactivation is not None:
                run.agent.actor_preactivation = stage.actor_preactivation
            if stage.tau is not None:
                run.agent.tau = stage.tau
                run.trainer.tau_reduced = True
            # From the config, not from the stage alone: a run started here with
            # --from-stage also takes the earlier stages' overrides, which hold from theirs on.
            run.trainer.reward_offset, run.trainer.n_step = run.config.held_overrides(
                run.stage_index
            )
            run.agent.bc_alpha = stage.bc_alpha
            steer_only = stage.bc_actions == "steer"
            run.agent.bc_mask = (True,) + (not steer_only,) * (run.agent.act_dim - 1)
            run.schedule_lr()  # the warm start's critic steps below run at the stage's rate
            if stage.replay == "clear":
                run.buffer.clear()
            elif stage.replay == "relabel" and len(run.buffer):
                weights = stage.task_config(run.config.layout).resolved_weights()
                run.buffer.relabel(weight_vector(weights))
            if stage.speed_command is not None and len(run.buffer):
                # The stored pedals become the command that holds the speed: the previous
                # stage held piecewise-constant targets, so this is what a command would
                # have been but at its target changes (1 step in 200 in full.yaml).
                run.buffer.set_actions(slice(1, None), HOLD_COMMAND)
            # After the relabel: the warm start's critic steps learn this stage's reward.
            unmasked = np.array(run.agent.learn_mask) & ~before
            if stage.warm_start is not None and unmasked.any() and len(run.buffer):
                self._warm_start(stage, unmasked)
            # After it: the anchor is the policy the stage's training starts from.
            run.agent.set_bc_anchor(stage.bc_reference == "entry_policy")
            run.agent.start_actor_average(stage.actor_average, stage.average_role == "judged")
            run.entry_eval_pending = stage.evaluate_on_entry
            run.logger.event(
                f"entered stage {stage.name} ({stage.kind}); replay: {stage.replay}; "
                f"learn mask {run.agent.learn_mask}; actor held {stage.hold_actor_steps:,} steps",
                run.trainer.env_steps,
            )
        run.stage_entered = True
        if not resumed:
            run.selection.reset()
        run.logger.stage_index(run.stage_index, run.trainer.env_steps)

    def _warm_start(self, stage: StageConfig, unmasked: np.ndarray) -> None:
        """Fit the newly unmasked actor outputs at the stored states to the stored applied
        actions, or to the stage's speed controller at its reward's optimal speed."""
        run = self.run
        stored = run.buffer.stored()
        target, what = stored.action, "stored applied actions"
        if stage.warm_start.target == "speed_controller":
            holding = self._speed_holding(stage)
            target = holding(stored.obs, stored.action)  # steering is not fitted (`unmasked`)
            what = f"the speed controller's gas/brake at {holding.speed:.1f} rad/s"
        loss = self._fit_actor(stored.obs, target, unmasked, stage.warm_start, "warm_start")
        run.logger.event(
            f"warm start of {stage.name}: actor outputs {unmasked.tolist()} fitted to "
            f"{what} at {len(run.buffer)} stored states, final MSE {loss:.4f}",
            run.trainer.env_steps,
        )

    def _speed_holding(self, stage: StageConfig) -> SpeedHolding:
        run = self.run
        speed_col = run.trainer.envs.envs[0].unwrapped.obs_names.index("speed")
        return SpeedHolding(stage, run.config.layout, speed_col)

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
        run = self.run
        loss = run.agent.imitate(obs, target, dims, ws.gradient_steps, ws.batch_size, ws.lr)
        if ws.critic_steps:
            held = run.agent.hold_actor
            run.agent.hold_actor = True  # TD3 then updates the critics (and targets) only
            try:
                critic = run.trainer.learn(ws.critic_steps)["critic_loss"]
            finally:
                run.agent.hold_actor = held
        else:
            critic = None
        run.logger.actor_fit(tag, loss, critic, run.trainer.env_steps)
        return loss
