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
from curriculum.stage_env import SteadySpeed, training_env
from tasks.action_mask import holding_command
from tasks.rewards import weight_vector


class StageEntry:
    """Enters the run's current stage (:meth:`enter`); ``run`` is the :class:`Run` whose
    ``config``, ``stage``, ``stage_index``, ``agent``, ``buffer``, ``trainer``, ``logger`` and
    ``selection`` it uses."""

    def __init__(self, run: Any) -> None:
        self.run = run

    def build_envs(self, rng_states: list[dict] | None = None) -> None:
        """The stage's training envs (at its speed level), the trainer's from now on; each
        env's track stream from ``rng_states`` where given (a resume), else seeded by the run,
        stage, env and (from the second on) speed level."""
        run = self.run
        level = run.scheduler.level
        envs = gym.vector.SyncVectorEnv(
            [
                functools.partial(
                    training_env,
                    run.stage,
                    run.config.layout,
                    (run.config.seed, run.stage_index, k) + ((level,) if level else ()),
                )
                for k in range(run.config.agent.num_envs)
            ]
        )
        if rng_states:
            for env, state in zip(envs.envs, rng_states, strict=True):
                env.rng.bit_generator.state = state
        if run.trainer.envs is not None:
            run.trainer.envs.close()
        run.trainer.set_envs(envs)

    def enter(self, resumed: bool = False) -> None:
        """Build the stage's training envs; on a fresh entry apply the stage's mask, overrides
        and replay policy (a resumed stage has them in its checkpoint already)."""
        run = self.run
        stage = run.stage
        self.build_envs(run.resumed_env_rngs if resumed else None)
        # The learner settings in force (each from the stage that set it on, so a --from-stage
        # run takes the earlier stages' too) and the stage's TD3+BC. On every entry, resumed or
        # not: the reward shaping and TD3+BC's reference are not checkpointed.
        bc = stage.bc
        steady = bc is not None and bc.reference == "speed_controller"
        reference = self._steady_speed(stage) if steady else None
        run.trainer.configure(run.config.learner_settings(run.stage_index), bc, reference)
        if not resumed:
            before = np.array(run.agent.learn_mask)
            run.agent.set_learn_mask(stage.learn_mask(run.agent.act_dim))
            run.schedule_lr()  # the warm start's critic steps below run at the stage's rate
            if stage.entry.replay == "clear":
                run.buffer.clear()
            elif stage.entry.replay == "relabel" and len(run.buffer):
                weights = stage.task_config(run.config.layout).resolved_weights()
                run.buffer.relabel(weight_vector(weights))
            if stage.speed_command is not None and len(run.buffer):
                self._relabel_commands(stage)
            # After the relabel: the warm start's critic steps learn this stage's reward.
            unmasked = np.array(run.agent.learn_mask) & ~before
            if stage.entry.warm_start is not None and unmasked.any() and len(run.buffer):
                self._warm_start(stage, unmasked)
            # After it: the anchor is the policy the stage's training starts from.
            run.agent.set_bc_anchor(bc is not None and bc.reference == "entry_policy")
            hand_over = stage.hand_over
            run.agent.start_actor_average(
                hand_over.actor_average, hand_over.average_role == "judged"
            )
            run.entry_eval_pending = stage.entry.evaluate
            run.logger.event(
                f"entered stage {stage.name} ({stage.kind}); replay: {stage.entry.replay}; "
                f"learn mask {run.agent.learn_mask}; "
                f"actor held {stage.entry.freeze_actor_steps:,} steps",
                run.trainer.env_steps,
            )
        run.stage_entered = True
        if not resumed:
            run.selection.reset()
        run.logger.stage_index(run.stage_index, run.trainer.env_steps)

    def _relabel_commands(self, stage: StageConfig) -> None:
        """The stored pedals become the speed command that holds each row's observed wheel
        speed under the stage's command dynamics; rows no command holds (below the command's
        floor, as a car pulling away from rest) are dropped. The previous stage held
        piecewise-constant targets, so this is what a command would have been but at its
        target changes (1 step in 200 in full.yaml)."""
        run = self.run
        stored = run.buffer.stored()
        task = stage.task_config(run.config.layout)
        command = stage.speed_command
        base = task.optimal_wheel_speed()  # SpeedCommandWrapper's default
        speed = task.wheel_speed(stored.obs[:, self._speed_col()].double())
        gas, brake, held = holding_command(
            speed, command.rate, command.leak, base, command.speed_range
        )
        commands = torch.stack([gas, brake], dim=-1).float()
        stored.action[:, 1:] = commands  # a view of the buffer's storage
        dropped = run.buffer.keep(held)
        run.logger.event(
            f"relabel of {stage.name}: stored pedals -> the commands that hold each row's "
            f"wheel speed; {dropped:,} rows no command holds dropped, {len(run.buffer):,} kept",
            run.trainer.env_steps,
        )

    def _speed_col(self) -> int:
        return self.run.trainer.envs.envs[0].unwrapped.obs_names.index("speed")

    def _warm_start(self, stage: StageConfig, unmasked: np.ndarray) -> None:
        """Fit the newly unmasked actor outputs at the stored states to the stored applied
        actions, or to the stage's speed controller at its reward's optimal speed."""
        run = self.run
        stored = run.buffer.stored()
        target, what = stored.action, "stored applied actions"
        if stage.entry.warm_start.target == "speed_controller":
            steady = self._steady_speed(stage)
            target = steady(stored.obs, stored.action)  # steering is not fitted (`unmasked`)
            what = f"the speed controller's gas/brake at {steady.speed:.1f} rad/s"
        loss = self._fit_actor(stored.obs, target, unmasked, stage.entry.warm_start, "warm_start")
        run.logger.event(
            f"warm start of {stage.name}: actor outputs {unmasked.tolist()} fitted to "
            f"{what} at {len(run.buffer)} stored states, final MSE {loss:.4f}",
            run.trainer.env_steps,
        )

    def _steady_speed(self, stage: StageConfig) -> SteadySpeed:
        run = self.run
        return SteadySpeed(stage, run.config.layout, self._speed_col())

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
            held = run.agent.freeze_actor
            run.agent.freeze_actor = True  # TD3 then updates the critics (and targets) only
            try:
                critic = run.trainer.learn(ws.critic_steps)["critic_loss"]
            finally:
                run.agent.freeze_actor = held
        else:
            critic = None
        run.logger.actor_fit(tag, loss, critic, run.trainer.env_steps)
        return loss
