"""The run loop: stages in order, one agent, periodic evaluation, checkpoints, TensorBoard.

Run directory (DESIGN.md)::

    runs/<name>/config.yaml          the resolved config that ran
    runs/<name>/tb/                  TensorBoard event files
    runs/<name>/checkpoints/latest.pt, <stage>.pt
    runs/<name>/eval/<stage>.json    evaluation when the stage ended (curriculum eval's keys)
    runs/<name>/state.json           where the run is now, readable while it runs
"""

from __future__ import annotations

import functools
import shutil
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.classical import PIDSteering, steering_gains
from agents.replay import ReplayBuffer
from agents.td3 import TD3
from agents.trainer import Trainer
from curriculum.checkpoint import load_checkpoint, save_checkpoint, write_json
from curriculum.config import (
    ActorFitConfig,
    LayoutConfig,
    RunConfig,
    StageConfig,
    dump_config,
    parse_config,
)
from curriculum.evaluate import anchor_laps
from curriculum.scheduler import Decision, StageScheduler, selection_score
from tasks.action_mask import SpeedTrackingController
from tasks.evaluation import TrainingTracks, evaluate, make_env
from tasks.metrics import EpisodeRecord, compute_metrics
from tasks.rewards import TERM_NAMES, weight_vector


class RunError(Exception):
    """A run that cannot start or go on; the message says why and what was kept."""


def stage_env_fn(
    stage: StageConfig,
    layout: LayoutConfig | None,
    speed_plan: Callable[[Any], np.ndarray] | None = None,
) -> Callable[[], gym.Env]:
    """A factory for one environment of ``stage`` (picklable, for vector envs); with
    ``speed_plan`` the target speed follows it (tasks.action_mask.SpeedPlanWrapper)."""
    return functools.partial(
        make_env,
        stage.task_config(layout),
        max_episode_steps=stage.max_episode_steps,
        masked=stage.masked,
        controller=stage_controller(stage),
        speed_plan=speed_plan,
    )


def stage_controller(stage: StageConfig) -> SpeedTrackingController:
    """The speed-tracking controller with the stage's gains."""
    c = stage.speed_controller
    return SpeedTrackingController(c.gas_gain, c.brake_gain, c.deadband, c.max_brake)


class SpeedHolding:
    """Actions with gas and brake replaced by what the stage's speed controller does at their
    states' observed speed, holding the speed the stage's reward pays most for
    (``optimal_speed``): the warm start's and TD3+BC's reference under ``speed_controller``.

    Called as ``holding(obs, action)`` on tensors (B, obs_dim) and (B, 3); the steering
    column is ``action``'s. ``speed`` is the held wheel speed, rad/s.
    """

    def __init__(self, stage: StageConfig, layout: LayoutConfig | None, speed_col: int) -> None:
        self.task = stage.task_config(layout)
        self.controller = stage_controller(stage)
        self.speed = float(self.task.wheel_speed(self.task.optimal_speed))
        self.speed_col = speed_col

    def __call__(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        wheel = self.task.wheel_speed(obs[:, self.speed_col])
        gas, brake = self.controller.gas_brake(wheel, self.speed)
        return torch.stack([action[:, 0], gas, brake], dim=-1)


def build_agent(config: RunConfig, env: gym.Env) -> TD3:
    space = env.action_space
    return TD3(
        env.observation_space.shape[0],
        space.shape[0],
        space.low,
        space.high,
        config.agent,
        seed=config.seed,
        mirror_signs=env.unwrapped.mirror_signs,
    )


def evaluate_agent(
    agent: TD3,
    stage: StageConfig,
    layout: LayoutConfig | None,
    seeds: list[int],
    record_positions: bool = False,
) -> tuple[dict[str, Any], list[EpisodeRecord]]:
    """Deterministic policy on the given track seeds; (metrics, episodes)."""
    episodes = evaluate(
        lambda obs: agent.act(obs, 0.0),
        seeds,
        stage_env_fn(stage, layout),
        record_positions=record_positions,
    )
    return compute_metrics(episodes), episodes


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class ForcedStop(KeyboardInterrupt):
    """A second stop signal before the run reached a safe point: it stops without saving."""


class Run:
    """One training run in ``run_dir``; :meth:`train` goes until the last stage ends.

    Args:
        config: the validated run config.
        run_dir: where everything is written.
        progress: called after each iteration with a dict of where the run stands.
    """

    def __init__(
        self,
        config: RunConfig,
        run_dir: str | Path,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.config = config
        self.dir = Path(run_dir)
        self.progress = progress or (lambda info: None)
        torch.set_num_threads(config.torch_threads)
        probe = stage_env_fn(config.stages[0], config.layout)()
        self.agent = build_agent(config, probe)
        self._check_layouts(probe)
        mirror_signs = probe.unwrapped.mirror_signs
        probe.close()
        a = config.agent
        self.buffer = ReplayBuffer(
            a.buffer_size, self.agent.obs_dim, self.agent.act_dim, len(TERM_NAMES), a.device
        )
        self.writer = None
        self.trainer = Trainer(
            self.agent, self.buffer, a, seed=config.seed, mirror_signs=mirror_signs
        )
        self.stage_index = 0
        self.stage_start = 0  # env steps when the current stage began
        self.next_eval = config.eval.every_steps  # stage steps of the next evaluation
        self.scheduler = StageScheduler(config.stages[0])
        self.last_eval: dict[str, Any] | None = None
        self.status = "new"
        self.elapsed = 0.0  # wall-clock seconds of training, summed over resumes
        self.completed: list[dict[str, Any]] = []  # stages ended so far, with why
        self.best_score: list[float] | None = None  # selection_score of the stage's best eval
        self.stage_entered = False  # the current stage's entry (mask, replay) has been applied
        self._env_rng_states: list[dict] = []  # training-track RNGs, restored on resume
        self._entry_eval_pending = False  # evaluate_on_entry, before the stage's first iteration
        self._anchors: dict[tuple[str, int], dict[str, EpisodeRecord]] = {}  # _anchor_laps

    # ------------------------------------------------------------------ set-up
    def _check_layouts(self, probe: gym.Env) -> None:
        """Every stage must share one observation and action layout (weights carry over)."""
        for stage in self.config.stages[1:]:
            env = stage_env_fn(stage, self.config.layout)()
            if (env.observation_space.shape, env.action_space.shape) != (
                probe.observation_space.shape,
                probe.action_space.shape,
            ):
                raise RunError(
                    f"stage {stage.name!r} has observation {env.observation_space.shape} and "
                    f"action {env.action_space.shape}, the first stage "
                    f"{probe.observation_space.shape} and {probe.action_space.shape}: every "
                    "stage needs the same layout"
                )
            env.close()

    @property
    def stage(self) -> StageConfig:
        return self.config.stages[self.stage_index]

    def create(self, overwrite: bool = False) -> None:
        """Make the run directory and write the resolved config; refuse to clobber a run."""
        if self.dir.exists() and any(self.dir.iterdir()):
            if not overwrite:
                raise RunError(
                    f"run directory {self.dir} already exists; pass --overwrite to replace it, "
                    f"--run-dir to choose another, or `curriculum resume {self.dir}`"
                )
            shutil.rmtree(self.dir)
        (self.dir / "checkpoints").mkdir(parents=True)
        (self.dir / "eval").mkdir()
        (self.dir / "config.yaml").write_text(dump_config(self.config))

    # ------------------------------------------------------------------ training
    def train(self) -> str:
        """Train to the end of the last stage; returns the final status."""
        from torch.utils.tensorboard import SummaryWriter  # import cost only when training

        self.writer = SummaryWriter(str(self.dir / "tb"))
        self.trainer.writer = self.writer
        if self.status not in ("new", "running"):
            raise RunError(f"the run in {self.dir} has {self.status}; nothing to train")
        self.status = "running"
        start = time.perf_counter() - self.elapsed
        # SIGTERM (a scheduler, `kill`) and Ctrl-C checkpoint and exit, but only between two
        # iterations: raised inside a replay write, they would save half-written slots.
        self._stop_signal: int | None = None
        previous = {s: signal.signal(s, self._defer_stop) for s in STOP_SIGNALS}
        try:
            while self.status == "running":
                # A checkpoint taken inside a stage resumes it as it was; one taken between
                # stages (the next one not yet entered) enters the next stage afresh.
                self._stop_point()
                self._enter_stage(resumed=self.stage_entered)
                decision = self._run_stage(start)
                self._end_stage(decision)
        except ForcedStop:
            self.status = "interrupted"
            self._write_state(error="stopped by a second signal; latest.pt is the last one saved")
            raise
        except KeyboardInterrupt:
            self.elapsed = time.perf_counter() - start
            self.status = "interrupted"
            self.save(self.dir / "checkpoints" / "latest.pt")
            self._write_state()
            raise
        except FloatingPointError as e:
            self.status = "failed"
            self._write_state(error=str(e))
            raise RunError(
                f"training stopped: {e}\nThe last good checkpoint, "
                f"{self.dir / 'checkpoints' / 'latest.pt'}, was left as it was."
            ) from None
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            if self.trainer.envs is not None:
                self.trainer.envs.close()
                self.trainer.envs = None
            self.writer.close()
        return self.status

    def _defer_stop(self, signum: int, frame: Any) -> None:
        """Signal handler: stop at the next safe point; a second signal stops at once."""
        if self._stop_signal is not None:
            raise ForcedStop
        self._stop_signal = signum

    def _stop_point(self) -> None:
        """A safe point: nothing half-written. Stop here if a signal asked for it."""
        if self._stop_signal is not None:
            raise KeyboardInterrupt

    def _enter_stage(self, resumed: bool = False) -> None:
        """Build the stage's training envs; on a fresh entry apply the stage's mask, overrides
        and replay policy (a resumed stage has them in its checkpoint already)."""
        stage = self.stage
        envs = gym.vector.SyncVectorEnv(
            [
                functools.partial(
                    _training_env,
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
        if not resumed:
            before = np.array(self.agent.learn_mask)
            self.agent.set_learn_mask(stage.learn_mask(self.agent.act_dim))
            # A stage's own value holds: the agent's one-off reductions (the paper's, at a
            # reward threshold) would otherwise undo it as soon as this stage's returns
            # crossed their threshold, for some seeds at the first iteration.
            if stage.exploration_noise is not None:
                self.agent.exploration_noise = stage.exploration_noise
                self.trainer.noise_reduced = True
            if stage.tau is not None:
                self.agent.tau = stage.tau
                self.trainer.tau_reduced = True
            # From the config, not from the stage alone: a run started here with
            # --from-stage also takes the earlier stages' overrides, which hold from theirs on.
            self.trainer.reward_offset, self.trainer.n_step = self.config.held_overrides(
                self.stage_index
            )
            self.agent.bc_alpha = stage.bc_alpha
            self._schedule_lr()  # the warm start's critic steps below run at the stage's rate
            if stage.replay == "clear":
                self.buffer.clear()
            elif stage.replay == "relabel" and len(self.buffer):
                weights = stage.task_config(self.config.layout).resolved_weights()
                self.buffer.relabel(weight_vector(weights))
            # After the relabel: the warm start's critic steps learn this stage's reward.
            unmasked = np.array(self.agent.learn_mask) & ~before
            if stage.warm_start is not None and unmasked.any() and len(self.buffer):
                self._warm_start(stage, unmasked)
            if stage.demonstration is not None:
                self._demonstrate(stage)
            self._entry_eval_pending = stage.evaluate_on_entry
            self.writer.add_text(
                "curriculum/events",
                f"entered stage {stage.name} ({stage.kind}); replay: {stage.replay}; "
                f"learn mask {self.agent.learn_mask}; actor held {stage.hold_actor_steps:,} steps",
                self.trainer.env_steps,
            )
        self.stage_entered = True
        if not resumed:
            self.best_score = None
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

    def _demonstrate(self, stage: StageConfig) -> None:
        """Drive with the classical controller, fit the actor's steering to it, then train the
        critics on what it did (StageConfig.demonstration)."""
        demo = stage.demonstration
        gains = steering_gains(stage.speed_mode)
        # Proportional terms only: stateless, so one controller serves every env row across
        # episode resets, and it is a function of the observation the actor can represent.
        pid = PIDSteering(gains["k_heading"], gains["k_cte"], act_dim=self.agent.act_dim)
        collected = self.trainer.demonstrate(pid, demo.steps, demo.noise)
        # Every stored state, the previous stage's too: the target is the controller's
        # steering there, whoever drove.
        obs = self.buffer.stored().obs
        target = torch.as_tensor(pid(obs.cpu().numpy()), device=obs.device)
        steer = np.array(self.agent.learn_mask)
        loss = self._fit_actor(obs, target, steer, demo, "demonstration")
        self.writer.add_text(
            "curriculum/events",
            f"demonstration in {stage.name}: {collected} steps driven by {pid!r}; actor "
            f"outputs {steer.tolist()} fitted to it, final MSE {loss:.4f}",
            self.trainer.env_steps,
        )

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
            held = self.agent.hold_actor
            self.agent.hold_actor = True  # TD3 then updates the critics (and targets) only
            try:
                critic = self.trainer.learn(ws.critic_steps)["critic_loss"]
            finally:
                self.agent.hold_actor = held
            self.writer.add_scalar(f"curriculum/{tag}_critic_loss", critic, self.trainer.env_steps)
        self.writer.add_scalar(f"curriculum/{tag}_mse", loss, self.trainer.env_steps)
        return loss

    def _run_stage(self, start: float) -> Decision:
        stage, every = self.stage, self.config.eval.every_steps
        if self._entry_eval_pending:  # the policy the stage starts from competes for best
            self._entry_eval_pending = False
            # Kept, so the stage's gain can be measured on other tracks than its own.
            self.save(self.dir / "checkpoints" / f"{stage.name}.entry.pt")
            decision = self._checkpointed_evaluation(self.trainer.env_steps - self.stage_start)
            if decision.action != "continue":
                return decision
        while True:
            self._stop_point()
            self._schedule_lr()
            held = self.trainer.env_steps - self.stage_start < stage.hold_actor_steps
            self.agent.hold_actor = held  # StageConfig.hold_actor_steps
            self.trainer.iteration()
            stage_steps = self.trainer.env_steps - self.stage_start
            self.elapsed = time.perf_counter() - start
            self.progress(self.progress_info())
            if stage_steps >= self.next_eval or stage_steps >= stage.max_steps:
                self.next_eval = (stage_steps // every + 1) * every
                decision = self._checkpointed_evaluation(stage_steps)
                if decision.action != "continue":
                    return decision

    def _schedule_lr(self) -> None:
        """agent.lr_final_fraction: the learning rates fall linearly over the stage's budget
        (and StageConfig.bc_alpha_final moves the TD3+BC weight).
        A function of the stage's progress alone, so a resumed run needs no extra state
        (torch's LambdaLR counts its own calls, which would have to be checkpointed and
        reset per stage)."""
        final = self.config.agent.lr_final_fraction
        done = min((self.trainer.env_steps - self.stage_start) / self.stage.max_steps, 1.0)
        self.agent.set_lr_scale(1.0 - (1.0 - final) * done)
        stage = self.stage
        if stage.bc_alpha_final is not None:  # StageConfig.bc_alpha_final, the same way
            self.agent.bc_alpha = stage.bc_alpha + (stage.bc_alpha_final - stage.bc_alpha) * done

    def _checkpointed_evaluation(self, stage_steps: int) -> Decision:
        """Evaluate, write state.json and latest.pt, and keep the stage's best checkpoint."""
        decision = self._evaluate(stage_steps)
        score = selection_score(self.last_eval, self.stage)
        if self.best_score is None or score > self.best_score:
            # The stage's best policy so far. It is chosen on the evaluation tracks, so
            # report it on other tracks (`curriculum eval --best --seed ...`). Saved before
            # latest.pt, and best_score with it: a resume from latest.pt knows this best.
            self.best_score = score
            self.save(self.dir / "checkpoints" / f"{self.stage.name}.best.pt")
        self._write_state()
        self.save(self.dir / "checkpoints" / "latest.pt")
        return decision

    def _evaluate(self, stage_steps: int) -> Decision:
        ev = self.config.eval
        seeds = list(range(ev.seed, ev.seed + ev.episodes))
        metrics, episodes = evaluate_agent(
            self.agent, self.stage, self.config.layout, seeds, record_positions=ev.plot
        )
        metrics["stage"] = self.stage.name
        metrics["env_steps"] = self.trainer.env_steps
        metrics["stage_steps"] = stage_steps
        self.last_eval = metrics
        decision = self.scheduler.observe(metrics, stage_steps)
        step = self.trainer.env_steps
        for key, value in metrics.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                self.writer.add_scalar(f"eval/{key}", value, step)
                self.writer.add_scalar(f"eval_{self.stage.name}/{key}", value, step)
        for c in decision.checks:
            if c["value"] is not None:
                self.writer.add_scalar(f"criteria/{c['metric']}/value", c["value"], step)
            self.writer.add_scalar(f"criteria/{c['metric']}/threshold", c["threshold"], step)
            self.writer.add_scalar(f"criteria/{c['metric']}/held", float(c["held"]), step)
        self.writer.add_text("curriculum/decision", f"{decision.action}: {decision.reason}", step)
        if ev.plot:
            self._log_lap_image(episodes[0], step)
        return decision

    def _log_lap_image(self, episode: EpisodeRecord, step: int) -> None:
        """The first evaluation track's lap by |CTE|; under gas and brake also by speed, and
        the speed profile beside the classical anchors' on the same track."""
        from tasks.plotting import plot_episode

        image = plot_episode(episode, episode.track)
        self.writer.add_image("eval/lap", image, step, dataformats="HWC")
        if self.stage.speed_mode != "acceleration":
            return
        image = plot_episode(episode, episode.track, color_by="speed")
        self.writer.add_image("eval/lap_speed", image, step, dataformats="HWC")
        from tasks.speed_profile import plot_speed_profile

        profiles = {f"TD3, step {step:,}": episode, **self._anchor_laps(episode.seed)}
        title = f"{self.stage.name}: track {episode.seed}"
        image = plot_speed_profile(profiles, episode.track, title=title)
        self.writer.add_image("eval/speed_profile", image, step, dataformats="HWC")

    def _anchor_laps(self, seed: int) -> dict[str, EpisodeRecord]:
        """The lap-time anchors on track ``seed``, driven once per stage (they do not learn)."""
        key = (self.stage.name, seed)
        if key not in self._anchors:
            self._anchors = {key: anchor_laps(self.stage, self.config.layout, seed)}
        return self._anchors[key]

    def _end_stage(self, decision: Decision) -> None:
        stage = self.stage
        self.agent.hold_actor = False
        best = self.dir / "checkpoints" / f"{stage.name}.best.pt"
        handed_over = "last"
        if stage.hand_over == "best" and best.is_file():
            payload = load_checkpoint(best)
            best_score = selection_score(payload["last_eval"], stage)
            if best_score > selection_score(self.last_eval, stage):
                # The weights are the best evaluation's; the gradient-step counter and the
                # random streams stay the run's own, so the next stage draws fresh noise
                # rather than replaying what was drawn since that evaluation.
                updates = self.agent.num_updates
                streams = {n: getattr(self.agent, n).get_state() for n in TD3._GENERATORS}
                self.agent.load_state_dict(payload["agent"])
                self.agent.num_updates = updates
                for name, state in streams.items():
                    getattr(self.agent, name).set_state(state)
                self.last_eval = payload["last_eval"]
                handed_over = f"best evaluation, stage step {self.last_eval['stage_steps']:,}"
                self.writer.add_text(
                    "curriculum/events",
                    f"stage {stage.name} hands over its {handed_over}",
                    self.trainer.env_steps,
                )
        self.save(self.dir / "checkpoints" / f"{stage.name}.pt")
        entry = self._entry_and_end()
        # The reason describes the stage's last evaluation (what the criteria saw); the
        # metrics are those of the weights handed over.
        write_json(
            self.dir / "eval" / f"{stage.name}.json",
            {
                **self.last_eval,
                "decision": decision.action,
                "reason": decision.reason,
                "handed_over": handed_over,
                **entry,
            },
        )
        self.writer.add_text(
            "curriculum/events",
            f"stage {stage.name} ended ({decision.action}): {decision.reason}",
            self.trainer.env_steps,
        )
        self.completed.append(
            {
                "stage": stage.name,
                "action": decision.action,
                "reason": decision.reason,
                "handed_over": handed_over,
                "env_steps": self.trainer.env_steps,
                "stage_steps": self.trainer.env_steps - self.stage_start,
            }
        )
        if decision.action == "stop":
            self.status = "stopped"
        elif self.stage_index == len(self.config.stages) - 1:
            self.status = "finished"
        else:
            self.stage_index += 1
            self.stage_entered = False
            self.stage_start = self.trainer.env_steps
            self.next_eval = self.config.eval.every_steps
            self.scheduler = StageScheduler(self.stage)
        self._write_state()
        self.save(self.dir / "checkpoints" / "latest.pt")

    def _entry_and_end(self) -> dict[str, Any]:
        """With evaluate_on_entry: the entry evaluation's headline metrics beside the handed-
        over weights', and the lap-time gain (1 - end / entry; 0.1 is a lap 10% faster),
        logged to TensorBoard and returned for the stage's eval JSON."""
        stage, history = self.stage, self.scheduler.history
        if not (stage.evaluate_on_entry and history):
            return {}
        keys = (
            "mean_lap_time_s",
            "median_lap_time_s",
            "avg_cte",
            "off_road_episodes",
            "lap_completion_rate",
            "mean_speed",
        )
        entry = {k: history[0]["metrics"].get(k) for k in keys}
        end = {k: self.last_eval.get(k) for k in keys}
        before, after = entry["mean_lap_time_s"], end["mean_lap_time_s"]
        gain = None if before is None or after is None else 1.0 - after / before
        step = self.trainer.env_steps
        for when, metrics in (("entry", entry), ("end", end)):
            if metrics["mean_lap_time_s"] is not None:
                tag = f"curriculum/{stage.name}/{when}_lap_time_s"
                self.writer.add_scalar(tag, metrics["mean_lap_time_s"], step)
        if gain is not None:
            self.writer.add_text(
                "curriculum/events",
                f"stage {stage.name}: mean lap {before:.2f} s on entry, {after:.2f} s at its "
                f"end ({gain:+.1%} faster)",
                step,
            )
        return {"entry": entry, "end": end, "lap_time_gain": gain}

    # ------------------------------------------------------------------ state
    def progress_info(self) -> dict[str, Any]:
        t = self.trainer
        return {
            "stage": self.stage.name,
            "stage_index": self.stage_index,
            "stages": len(self.config.stages),
            "stage_steps": t.env_steps - self.stage_start,
            "stage_budget": self.stage.max_steps,
            "env_steps": t.env_steps,
            "episodes": t.episodes,
            "gradient_steps": self.agent.num_updates,
            "recent_return": float(np.mean(t.recent_returns)) if t.recent_returns else None,
            "last_eval": self.last_eval,
            "elapsed_s": self.elapsed,
        }

    def _write_state(self, error: str | None = None) -> None:
        info = self.progress_info()
        if info["last_eval"] is not None:
            info["last_eval"] = {k: v for k, v in info["last_eval"].items() if k != "per_episode"}
        info.update(
            status=self.status,
            run=self.config.name,
            completed_stages=self.completed,
            history=self.scheduler.history,  # every evaluation of the current stage
        )
        if error:
            info["error"] = error
        write_json(self.dir / "state.json", info)

    def save(self, path: Path) -> None:
        """Write a checkpoint of everything needed to continue; refuses non-finite weights, so
        the last good checkpoint is never replaced by a broken one."""
        bad = self.agent.non_finite_modules()
        if bad:
            raise FloatingPointError(f"non-finite weights in {', '.join(bad)}; not saved to {path}")
        save_checkpoint(
            path,
            {
                "config": self.config.model_dump(mode="json"),
                "stage_index": self.stage_index,
                "stage_name": self.stage.name,
                "stage_start": self.stage_start,
                "stage_entered": self.stage_entered,
                "next_eval": self.next_eval,
                "status": self.status,
                "elapsed": self.elapsed,
                "last_eval": self.last_eval,
                "agent": self.agent.state_dict(),
                "buffer": self.buffer.state_dict(),
                "trainer": self.trainer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "completed": self.completed,
                "best_score": self.best_score,
                "env_rngs": [e.rng.bit_generator.state for e in self.trainer.envs.envs]
                if self.trainer.envs is not None
                else [],
            },
        )

    def init_from(self, checkpoint: str | Path, stage: str) -> None:
        """Start this new run at ``stage`` with the agent and replay buffer of a checkpoint
        (for example another run's ``checkpoints/<previous stage>.pt``). A stage with
        ``replay: clear`` never reads the saved transitions, so they are not loaded, and this
        run's buffer may then differ from the saved one (another ``agent.buffer_size``)."""
        names = [s.name for s in self.config.stages]
        if stage not in names:
            raise RunError(f"--from-stage {stage!r} is not a stage of this config: {names}")
        index = names.index(stage)
        payload = load_checkpoint(checkpoint)
        try:
            self.agent.load_state_dict(payload["agent"])
            if self.config.stages[index].replay != "clear":
                self.buffer.load_state_dict(payload["buffer"])
        except ValueError as e:
            raise RunError(f"cannot start from {checkpoint}: {e}") from None
        self.stage_index = index
        self.scheduler = StageScheduler(self.stage)
        # The step counters start at 0 in the new run, but the policy is trained: no
        # uniform-random warm-up steps.
        self.trainer.skip_warmup = True

    @classmethod
    def from_checkpoint(cls, path: str | Path, run_dir: str | Path | None = None) -> Run:
        """Rebuild a run (agent, buffer, counters, scheduler) from a checkpoint."""
        payload = load_checkpoint(path)
        config = parse_config(payload["config"], f"{path} (embedded config)")
        run = cls(config, run_dir or Path(path).parent.parent)
        run.agent.load_state_dict(payload["agent"])
        run.buffer.load_state_dict(payload["buffer"])
        run.trainer.load_state_dict(payload["trainer"])
        run.stage_index = payload["stage_index"]
        run.stage_start = payload["stage_start"]
        run.next_eval = payload["next_eval"]
        run.scheduler = StageScheduler(run.stage)
        run.scheduler.load_state_dict(payload["scheduler"])
        run.last_eval = payload["last_eval"]
        run.elapsed = payload["elapsed"]
        run.status = "running" if payload["status"] == "interrupted" else payload["status"]
        run.stage_entered = payload["stage_entered"]
        run.completed = payload["completed"]
        run.best_score = payload["best_score"]
        run._env_rng_states = payload["env_rngs"]
        return run


def _training_env(stage: StageConfig, layout: LayoutConfig | None, seed: int) -> gym.Env:
    """A training env whose every episode is on a fresh training-only track."""
    return TrainingTracks(stage_env_fn(stage, layout)(), seed)
