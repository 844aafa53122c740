"""Off-policy training loop: collect from a gymnasium vector env, learn with TD3.

One :class:`Trainer` lives for a whole run; :meth:`Trainer.set_envs` swaps the vector env
between curriculum stages while the agent, the replay buffer and the counters carry over.
It knows nothing of stages: the caller decides when to evaluate and when to stop.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.config import LearnerSettings, TD3BCConfig, TD3Config
from agents.replay import Batch, ReplayBuffer
from agents.symmetric import mirror_sign_arrays
from agents.td3 import TD3
from tasks.rewards import TERM_NAMES, weight_vector


class Trainer:
    """TD3 on a vector env, with the paper's iteration schedule or a per-step schedule.

    Args:
        agent: the learner; its ``exploration_noise`` and ``tau`` are changed by the
            step reductions (and, with ``reward_offset`` and ``n_step``, by
            :meth:`configure`).
        buffer: replay storage; stores the applied action and the raw reward terms.
        config: the agent's hyperparameters (schedule, warm-up, reductions).
        seed: seeds warm-up actions.
        mirror_signs: (obs_dim,) and (act_dim,) arrays of +-1 that mirror a transition (the
            task's ``mirror_signs``); used when ``config.mirror_fraction`` > 0.
    """

    def __init__(
        self,
        agent: TD3,
        buffer: ReplayBuffer,
        config: TD3Config,
        seed: int = 0,
        mirror_signs: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.agent, self.buffer, self.config = agent, buffer, config
        # ``train/*`` and ``episode/*`` scalars as (tag, value, env step), until the caller
        # takes them (take_scalars) to log them; the trainer writes no files.
        self.scalars: list[tuple[str, float, int]] = []
        self._mirror = None
        if mirror_signs is not None and config.mirror_fraction > 0:
            self._mirror = tuple(
                torch.as_tensor(m, dtype=torch.float32, device=agent.device)
                for m in mirror_sign_arrays(mirror_signs, agent.obs_dim, agent.act_dim)
            )
        self.rng = np.random.default_rng(seed)
        self.env_steps = 0  # transitions collected, summed over envs
        self.episodes = 0
        self.iterations = 0
        self.recent_returns: deque[float] = deque(maxlen=20)
        self.noise_reduced = self.tau_reduced = False
        # Uniform-random warm-up fills an empty buffer; a run started from trained weights and
        # their buffer (curriculum --from-stage --init) skips it.
        self.skip_warmup = False
        # Env steps of the run this one started from (curriculum --from-stage --init): the
        # paper's tau reduction waits for the whole run's min_steps, not this run's.
        self.steps_before = 0
        self.envs: gym.vector.VectorEnv | None = None
        self._utd_debt = 0.0
        # Subtracted from rewards before the critics see them; a curriculum stage may change it
        # (its reward has another scale), so it lives here and is checkpointed, like agent.tau.
        self.reward_offset: float = config.reward_offset
        # Steps per critic target (TD3Config.n_step); a curriculum stage may change it too.
        self.n_step: int = config.n_step
        # TD3+BC's reference action: (obs (B, obs_dim), stored action (B, act_dim)) -> (B,
        # act_dim). None pulls the actor towards the stored action. Set by configure; not
        # checkpointed (the stage's config rebuilds it on resume).
        self.bc_reference: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None
        self._shaping: torch.Tensor | None = None
        self.set_reward_shaping(config.reward_shaping)

    def configure(
        self,
        settings: LearnerSettings,
        bc: TD3BCConfig | None = None,
        bc_reference: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    ) -> None:
        """Take a curriculum stage's learner settings (``RunConfig.learner_settings``, in
        force from the stage that set each on), its TD3+BC (None: plain TD3) and TD3+BC's
        reference action (``self.bc_reference``; None: the stored action). The agent takes
        its own (:meth:`TD3.configure`). Safe to repeat with the same settings: a resumed
        stage does, as its reward shaping and reference are not checkpointed."""
        self.agent.configure(settings, bc)
        # A stage's own value stands: the one-off reductions (the paper's, at a reward
        # threshold) would otherwise undo it as soon as the stage's returns crossed their
        # threshold, for some seeds at the first iteration.
        if settings.exploration_noise is not None:
            self.noise_reduced = True
        if settings.tau is not None:
            self.tau_reduced = True
        self.reward_offset = settings.reward_offset
        self.n_step = settings.n_step
        self.set_reward_shaping(settings.reward_shaping)
        self.bc_reference = bc_reference

    def set_reward_shaping(self, weights: dict[str, float]) -> None:
        """Weights of named raw terms the critics learn on top of the stored reward from now
        on (TD3Config.reward_shaping); {} learns the reward as stored."""
        if not weights:
            self._shaping = None
            return
        if self.buffer.num_terms != len(TERM_NAMES):
            raise ValueError(
                f"reward_shaping needs a buffer storing the {len(TERM_NAMES)} raw reward "
                f"terms; this one stores {self.buffer.num_terms}"
            )
        w = weight_vector(weights)
        self._shaping = torch.as_tensor(w, dtype=torch.float32, device=self.agent.device)

    # ------------------------------------------------------------------ environments
    def set_envs(self, envs: gym.vector.VectorEnv, seed: int | None = None) -> None:
        """Start collecting from ``envs`` (reset here); the previous envs are not closed."""
        self.envs = envs
        self.buffer.cut_streams()  # the new envs' first steps follow no stored transition
        n = envs.num_envs
        self._obs, _ = envs.reset(seed=seed)
        self._autoreset = np.zeros(n, dtype=bool)
        self._ep_return = np.zeros(n)
        self._ep_len = np.zeros(n, dtype=np.int64)
        self._ep_abs_cte = np.zeros(n)
        self._ep_speed = np.zeros(n)
        self._ep_terms = np.zeros((n, len(TERM_NAMES)))
        self._low = envs.single_action_space.low.astype(np.float64)
        self._high = envs.single_action_space.high.astype(np.float64)

    # ------------------------------------------------------------------ one iteration
    def iteration(self) -> dict[str, float]:
        """Collect, then learn, by the configured schedule; returns this iteration's stats.

        'iteration' (the paper): step until every env has finished at least one episode, then
        take max(collected, min_gradient_steps) gradient steps. 'per_step': one vector step,
        then utd_ratio gradient steps per collected transition.
        """
        if self.envs is None:
            raise RuntimeError("call set_envs() before iteration()")
        start = time.perf_counter()
        finished = np.zeros(self.envs.num_envs, dtype=bool)
        returns: list[float] = []
        collected = 0
        while True:
            n, done, ep_returns = self._vector_step()
            collected += n
            finished |= done
            returns.extend(ep_returns)
            if self.config.schedule == "per_step" or finished.all():
                break
        collect_time = time.perf_counter() - start

        if self.config.schedule == "iteration":
            updates = max(collected, self.config.min_gradient_steps)
        else:
            self._utd_debt += collected * self.config.utd_ratio
            updates = int(self._utd_debt)
            self._utd_debt -= updates
        start = time.perf_counter()
        losses = self.learn(updates) if len(self.buffer) >= self.config.batch_size else {}
        learn_time = time.perf_counter() - start

        self.iterations += 1
        if returns:
            self._step_reductions(float(np.mean(returns)))
        stats = {
            "collected": collected,
            "gradient_steps": losses.get("gradient_steps", 0),
            "env_steps_per_s": collected / max(collect_time, 1e-9),
            "gradient_steps_per_s": losses.get("gradient_steps", 0) / max(learn_time, 1e-9),
            "collect_s": collect_time,
            "learn_s": learn_time,
            "exploration_noise": self.agent.exploration_noise,
            "tau": self.agent.tau,
            "actor_lr": self.agent.actor_optim.param_groups[0]["lr"],
            "critic_lr": self.agent.critic_optim.param_groups[0]["lr"],
            **{k: v for k, v in losses.items() if k != "gradient_steps"},
        }
        if returns:
            stats["iteration_avg_return"] = float(np.mean(returns))
        self._log("train", stats, skip=("collected", "collect_s", "learn_s"))
        return stats

    def learn(self, updates: int) -> dict[str, float]:
        """``updates`` TD3 gradient steps on uniformly sampled batches; mean losses."""
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        generator = self.agent.sample_generator
        if self.n_step > 1 and updates > 0:
            # The buffer does not change during these updates: every slot's n-step return
            # once, so a gradient step gathers its batch's instead of following n links.
            stored = self.buffer.stored()
            returns = self.buffer.n_step_returns(
                self.n_step, self.config.gamma, self._critic_reward(stored.reward, stored.terms)
            )
        for _ in range(updates):
            if self.n_step == 1:
                batch = self.buffer.sample(self.config.batch_size, generator)
                batch = batch._replace(reward=self._critic_reward(batch.reward, batch.terms))
            else:
                batch = self.buffer.sample_n_step(self.config.batch_size, returns, generator)
            batch = self._with_terminal_offset(batch)
            if self._mirror is not None:
                batch = self._mirrored(batch, generator)
            if self.bc_reference is not None and self.agent.bc_alpha is not None:
                batch = batch._replace(bc_action=self.bc_reference(batch.obs, batch.action))
            out = self.agent.update(batch)
            for k, v in out.items():
                if v is not None:
                    sums[k] = sums.get(k, 0.0) + v
                    counts[k] = counts.get(k, 0) + 1
        means = {k: sums[k] / counts[k] for k in sums}
        means["gradient_steps"] = updates
        return means

    def _critic_reward(self, reward: torch.Tensor, terms: torch.Tensor) -> torch.Tensor:
        """What the critics learn from: (reward + shaping - offset) * scale, (B,) -> (B,)."""
        if self._shaping is not None:
            reward = reward + terms @ self._shaping
        offset, scale = self.reward_offset, self.config.reward_scale
        if offset != 0.0 or scale != 1.0:
            reward = (reward - offset) * scale
        return reward

    def _with_terminal_offset(self, batch: Batch) -> Batch:
        """Terminated rows also get the discounted value of the offset stream their episode no
        longer earns, ``-discount * offset * scale / (1 - gamma)``. Every on-road value is then
        shifted by the same ``-offset * scale / (1 - gamma)`` as a terminal state, and the
        offset leaves the optimal policy unchanged; without it, ending the episode would pay
        the offset back from then on (with offset 10, gamma 0.97: ~330 reward units)."""
        if self.reward_offset == 0.0:
            return batch
        gamma = self.config.gamma
        discount = gamma if batch.discount is None else batch.discount
        value = -self.reward_offset * self.config.reward_scale / (1.0 - gamma)
        return batch._replace(reward=batch.reward + discount * batch.terminated * value)

    # ------------------------------------------------------------------ internals
    def _mirrored(self, batch: Batch, generator: torch.Generator) -> Batch:
        """``batch`` with a random ``mirror_fraction`` of its rows mirrored."""
        obs_sign, act_sign = self._mirror
        n = batch.obs.shape[0]
        flip = torch.rand(n, 1, generator=generator, device=obs_sign.device)
        flip = flip < self.config.mirror_fraction
        o = torch.where(flip, obs_sign, 1.0)
        a = torch.where(flip, act_sign, 1.0)
        return batch._replace(
            obs=batch.obs * o,
            next_obs=batch.next_obs * o,
            action=batch.action * a,
            next_action=None if batch.next_action is None else batch.next_action * a,
        )

    def _vector_step(self) -> tuple[int, np.ndarray, list[float]]:
        """One step of every env; stores the valid transitions. Returns (stored, done, returns)."""
        envs, obs = self.envs, self._obs
        if self.env_steps < self.config.warmup_steps and not self.skip_warmup:
            action = self.rng.uniform(self._low, self._high, size=(envs.num_envs, len(self._low)))
        else:
            action = self.agent.act(obs, self.agent.exploration_noise)
        next_obs, reward, terminated, truncated, info = envs.step(action)

        # Gymnasium's next-step autoreset: a row that ended last step was reset by this call,
        # its "transition" is (final obs -> first obs) and must not be stored.
        valid = ~self._autoreset
        terms = info["raw_reward_terms"]
        if valid.any():
            self.buffer.add_batch(
                obs[valid],
                info["applied_action"][valid],
                reward[valid],
                terms[valid],
                next_obs[valid],
                terminated[valid],
                stream=np.flatnonzero(valid),
                episode_end=(terminated | truncated)[valid],
            )
        n = int(valid.sum())
        self.env_steps += n

        v = valid.astype(np.float64)
        self._ep_return += reward * v
        self._ep_len += valid
        self._ep_abs_cte += np.abs(info["cte"]) * v
        self._ep_speed += info["speed"] * v
        weighted = np.stack([info["reward_terms"][name] for name in TERM_NAMES], axis=1)
        self._ep_terms += weighted * v[:, None]

        done = valid & (terminated | truncated)
        returns = self._ep_return[done].tolist()
        for k in np.flatnonzero(done):
            self._log_episode(k, bool(info["off_road"][k]), bool(info["lap_complete"][k]))
        self._autoreset = terminated | truncated
        self._obs = next_obs
        return n, done, returns

    def _log_episode(self, k: int, off_road: bool, lap_complete: bool) -> None:
        self.episodes += 1
        length = max(int(self._ep_len[k]), 1)
        ret = float(self._ep_return[k])
        self.recent_returns.append(ret)
        stats = {
            "reward": ret,
            "length": length,
            "avg_cte": self._ep_abs_cte[k] / length,
            "mean_speed": self._ep_speed[k] / length,
            "off_road": float(off_road),
            "lap_complete": float(lap_complete),
            **{f"terms/{name}": self._ep_terms[k, j] for j, name in enumerate(TERM_NAMES)},
        }
        self._log("episode", stats)
        self._ep_return[k] = self._ep_len[k] = self._ep_abs_cte[k] = self._ep_speed[k] = 0
        self._ep_terms[k] = 0.0

    def _step_reductions(self, avg_return: float) -> None:
        """The paper's one-off reductions of exploration noise and tau at reward thresholds."""
        nr, tr = self.config.noise_reduction, self.config.tau_reduction
        if nr is not None and not self.noise_reduced and avg_return >= nr.reward_threshold:
            self.agent.exploration_noise = nr.value
            self.noise_reduced = True
        if (
            tr is not None
            and not self.tau_reduced
            and avg_return >= tr.reward_threshold
            and self.env_steps + self.steps_before >= tr.min_steps
        ):
            self.agent.tau = tr.value
            self.tau_reduced = True

    def _log(self, prefix: str, stats: dict[str, Any], skip: tuple[str, ...] = ()) -> None:
        for key, value in stats.items():
            if key not in skip and value is not None:
                self.scalars.append((f"{prefix}/{key}", float(value), self.env_steps))

    def take_scalars(self) -> list[tuple[str, float, int]]:
        """The scalars logged since the last call, (tag, value, env step) in order; cleared."""
        taken, self.scalars = self.scalars, []
        return taken

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Counters, warm-up RNG and reduction flags (the agent and buffer save themselves)."""
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "iterations": self.iterations,
            "recent_returns": list(self.recent_returns),
            "noise_reduced": self.noise_reduced,
            "tau_reduced": self.tau_reduced,
            "skip_warmup": self.skip_warmup,
            "steps_before": self.steps_before,
            "utd_debt": self._utd_debt,
            "reward_offset": self.reward_offset,
            "n_step": self.n_step,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env_steps, self.episodes = state["env_steps"], state["episodes"]
        self.iterations = state["iterations"]
        self.recent_returns = deque(state["recent_returns"], maxlen=self.recent_returns.maxlen)
        self.noise_reduced, self.tau_reduced = state["noise_reduced"], state["tau_reduced"]
        self._utd_debt = state["utd_debt"]
        self.skip_warmup = bool(state["skip_warmup"])
        self.steps_before = int(state.get("steps_before", 0))  # absent before 2026-12-25
        self.reward_offset = float(state["reward_offset"])
        self.n_step = int(state["n_step"])
        self.rng.bit_generator.state = state["rng"]
