"""Peers on the same task: Stable-Baselines3's TD3, SAC, PPO and DDPG and rsl-rl-lib's PPO, each
at its library's default hyperparameters.

What is set explicitly, and only this (``peer_settings`` lists it for peer.json): device "cpu";
the seed; ``NormalActionNoise(sigma=0.1)`` for TD3 and DDPG (SB3's TD3/DDPG explore with no
noise at all by default; 0.1 is SB3's documented example); for rsl-rl, which has no defaults for
a runner, its documented example configuration (``rsl_rl_ppo_config``) on 8 envs. SB3 trains on
one env, its default.

A peer knows nothing of stages or run directories (curriculum/experiments/peers.py does):
it is built from an env factory, trains for a step budget, calls ``evaluate(policy)`` every
``eval_every`` env steps and a ``checkpoint(peer, metrics)`` hook after each evaluation, and
gives a deterministic batched ``policy`` and everything needed to resume (``state_dict``).
Stable-Baselines3 is imported only when a peer of it is built.
"""

from __future__ import annotations

import copy
import functools
import importlib.metadata
import io
import math
import random
import tempfile
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from tasks.evaluation import Policy, TrainingTracks

SB3_ALGOS = {"sb3_td3": "TD3", "sb3_sac": "SAC", "sb3_ppo": "PPO", "sb3_ddpg": "DDPG"}
"""Peer names of Stable-Baselines3's algorithms, and their class names."""
PEER_ALGOS = (*SB3_ALGOS, "rsl_rl_ppo")
"""Every peer, by the name ``curriculum peer ALGO`` takes."""
ACTION_NOISE_SIGMA = 0.1
"""Gaussian exploration noise of TD3 and DDPG (SB3's documented example; its default is none)."""
NOISY = ("sb3_td3", "sb3_ddpg")
RSL_RL_NUM_ENVS = 8
"""Parallel envs of rsl-rl's PPO (a gymnasium SyncVectorEnv; rsl-rl has no default)."""
PROGRESS_EVERY_S = 0.1
"""Progress reports at most this often (seconds); after every evaluation in any case."""

EnvFn = Callable[[int], gym.Env]
"""Builds training env ``k`` (0, 1, ...) of a peer."""
Metrics = dict[str, Any]


class PeerError(Exception):
    """A peer that cannot be built or continued; the message says why and what to do."""


class PeerStopped(Exception):
    """Raised at a safe point when ``should_stop`` asked to stop; the checkpoint hook ran."""


def import_sb3() -> Any:
    """The ``stable_baselines3`` module, or a PeerError naming the extra that installs it."""
    try:
        import stable_baselines3
    except ImportError as e:
        raise PeerError(
            "the Stable-Baselines3 peers (td3, sac, ppo, ddpg) need stable-baselines3, which is "
            f'not installed ({e}); install the extra: pip install -e ".[peers]"'
        ) from None
    return stable_baselines3


def library_version(algo: str) -> str:
    """The library of ``algo`` with its installed version, e.g. 'stable-baselines3 2.9.2'."""
    check_algo(algo)
    name = "rsl-rl-lib" if algo == "rsl_rl_ppo" else "stable-baselines3"
    if name == "stable-baselines3":
        import_sb3()
    return f"{name} {importlib.metadata.version(name)}"


def check_algo(algo: str) -> None:
    if algo not in PEER_ALGOS:
        raise PeerError(f"unknown peer algorithm {algo!r}; known: {', '.join(PEER_ALGOS)}")


def rsl_rl_ppo_config() -> dict[str, Any]:
    """rsl-rl's documented minimal PPO configuration (docs/guide/configuration.rst, "Example
    Configuration"), everything else at the library's defaults. The critic sees the actor's
    observations: this task has no privileged ones."""
    return {
        "num_steps_per_env": 24,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "save_interval": 100,
        "algorithm": {"class_name": "PPO"},
        "actor": {
            "class_name": "MLPModel",
            "distribution_cfg": {"class_name": "GaussianDistribution"},
        },
        "critic": {"class_name": "MLPModel"},
    }


def _merged(base: dict, overrides: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


def peer_settings(algo: str, seed: int, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every setting of ``algo`` that is not its library's default (peer.json's "settings").

    ``overrides`` (tests only) are constructor keywords of the SB3 class, or for rsl_rl_ppo
    ``num_envs`` and keys merged into the runner config."""
    check_algo(algo)
    overrides = dict(overrides or {})
    settings: dict[str, Any] = {"device": "cpu", "seed": int(seed)}
    if algo == "rsl_rl_ppo":
        settings["num_envs"] = int(overrides.pop("num_envs", RSL_RL_NUM_ENVS))
        settings["train_cfg"] = _merged(rsl_rl_ppo_config(), overrides)
        return settings
    if algo in NOISY:
        settings["action_noise"] = {
            "class": "NormalActionNoise",
            "mean": 0.0,
            "sigma": ACTION_NOISE_SIGMA,
        }
    return {**settings, **overrides}


# ---------------------------------------------------------------------------------- state
def _rng_state() -> dict[str, Any]:
    """Python, numpy (global) and torch RNG states, as plain containers and tensors (they
    load with torch.load(weights_only=True))."""
    # The legacy global numpy RNG is the one SB3 uses (NormalActionNoise, set_random_seed).
    kind, key, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002
    return {
        "python": random.getstate(),
        "numpy": [kind, key.tolist(), pos, has_gauss, gauss],
        "torch": torch.get_rng_state(),
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    kind, key, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, np.array(key, dtype=np.uint32), pos, has_gauss, gauss))  # noqa: NPY002
    torch.set_rng_state(state["torch"])


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002  (as SB3's set_random_seed)
    torch.manual_seed(seed)


def _track_wrappers(env: gym.Env) -> list[TrainingTracks]:
    """The TrainingTracks wrappers inside ``env`` (their RNG picks the next training track)."""
    found = []
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TrainingTracks):
            found.append(env)
        env = env.env
    return found


# ---------------------------------------------------------------------------------- peers
class Peer(ABC):
    """One peer algorithm on its training envs. Subclasses: SB3Peer, RslRlPeer."""

    algo: str

    def __init__(self, algo: str, seed: int, overrides: dict[str, Any] | None) -> None:
        self.algo = algo
        self.settings = peer_settings(algo, seed, overrides)
        self.library = library_version(algo)
        self.episodes = 0
        self._evaluated_at = -1  # env steps of the last evaluation
        self._saved_at = -1  # env steps of the last checkpoint
        self._last_progress = 0.0

    # ------------------------------------------------------------------ counters
    @property
    @abstractmethod
    def env_steps(self) -> int:
        """Environment steps driven so far (summed over envs)."""

    @property
    @abstractmethod
    def gradient_steps(self) -> int:
        """The library's own count of updates."""

    @abstractmethod
    def recent_return(self) -> float | None:
        """Mean return of the last (up to 100) training episodes."""

    def counters(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "gradient_steps": self.gradient_steps,
            "recent_return": self.recent_return(),
        }

    @abstractmethod
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions (n, act_dim) for observations (n, obs_dim)."""

    # ------------------------------------------------------------------ training
    def train(
        self,
        total_steps: int,
        eval_every: int,
        evaluate: Callable[[Policy], Metrics],
        checkpoint: Callable[[Peer, Metrics | None], None],
        progress: Callable[[Peer], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> bool:
        """Train until ``total_steps`` env steps (a resumed peer goes on from its own count).

        ``evaluate(self.policy)`` runs whenever ``eval_every`` more steps have passed and once
        the budget is used; ``checkpoint(self, metrics)`` follows each evaluation, at a point
        where ``state_dict`` is consistent. When ``should_stop()`` turns true, the next such
        point calls ``checkpoint(self, None)`` (unless it just ran) and training stops.
        Returns True when the budget was used, False when stopped.
        """
        self._total, self._every = int(total_steps), int(eval_every)
        self._next_eval = (self.env_steps // self._every + 1) * self._every
        self._evaluate, self._checkpoint = evaluate, checkpoint
        self._progress = progress or (lambda peer: None)
        self._should_stop = should_stop or (lambda: False)
        try:
            if self.env_steps < self._total:
                self._learn(self._total - self.env_steps)
            self._safe_point()  # the budget's last evaluation, where the library ends past it
        except PeerStopped:
            return False
        return True

    def _safe_point(self) -> None:
        """Between two steps (or iterations): evaluate when due, stop when asked."""
        steps = self.env_steps
        due = steps >= self._next_eval or steps >= self._total
        if due and steps > self._evaluated_at:
            metrics = self._evaluate(self.policy)
            self._evaluated_at = steps
            self._next_eval = (steps // self._every + 1) * self._every
            self._checkpoint(self, metrics)
            self._saved_at = steps
            self._progress(self)
            self._last_progress = time.perf_counter()
        if self._should_stop():
            if self._saved_at != steps:
                self._checkpoint(self, None)
                self._saved_at = steps
            raise PeerStopped
        now = time.perf_counter()
        if now - self._last_progress >= PROGRESS_EVERY_S:
            self._last_progress = now
            self._progress(self)

    @abstractmethod
    def _learn(self, steps: int) -> None:
        """Run the library's training loop for ``steps`` more env steps, calling _safe_point."""

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume (plain containers, tensors and bytes)."""
        return {
            "algo": self.algo,
            "settings": self.settings,
            "episodes": self.episodes,
            "rng": _rng_state(),
            "env_rngs": [t.rng.bit_generator.state for t in self._tracks()],
            **self._library_state(),
        }

    def _restore_common(self, state: dict[str, Any]) -> None:
        self.episodes = state["episodes"]
        self._evaluated_at = self._saved_at = self.env_steps
        _set_rng_state(state["rng"])

    @abstractmethod
    def _tracks(self) -> list[TrainingTracks]: ...

    @abstractmethod
    def _library_state(self) -> dict[str, Any]: ...

    @abstractmethod
    def policy_state(self) -> dict[str, Any]:
        """What ``load_policy`` needs to rebuild the deterministic policy."""

    @abstractmethod
    def close(self) -> None:
        """Close the training envs."""


def _restore_tracks(tracks: list[TrainingTracks], states: list[dict] | None) -> None:
    """Put the training-track RNGs back, so a resumed peer drives the tracks it would have."""
    if not states:
        return
    if len(states) != len(tracks):
        raise PeerError(f"the checkpoint has {len(states)} training envs, this peer {len(tracks)}")
    for track, state in zip(tracks, states, strict=True):
        track.rng.bit_generator.state = state


class SB3Peer(Peer):
    """A Stable-Baselines3 algorithm (TD3, SAC, PPO, DDPG) on one training env.

    Evaluations and checkpoints happen in a ``BaseCallback``: for the off-policy algorithms at
    the start of each rollout (one env step with the default ``train_freq=1``), where the
    previous step is stored and trained on, so a resume (model and replay buffer,
    ``learn(..., reset_num_timesteps=False)``) continues exactly there, except that the
    episode in progress is dropped and the next starts on the next training track. PPO is
    evaluated after the env step that reaches the interval, inside its 2,048-step rollout;
    its rollout buffer is not saved, so a resumed PPO collects a fresh rollout (the
    interrupted one's steps stay counted). PPO stops at the budget exactly: a last partial
    rollout is driven but not learned from (a full one is, then evaluated).
    """

    def __init__(
        self,
        algo: str,
        env_fn: EnvFn,
        seed: int,
        overrides: dict[str, Any] | None = None,
        state: dict[str, Any] | None = None,
    ) -> None:
        sb3 = import_sb3()
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.noise import NormalActionNoise
        from stable_baselines3.common.vec_env import DummyVecEnv

        super().__init__(algo, seed, overrides)
        cls = getattr(sb3, SB3_ALGOS[algo])
        self.vec_env = DummyVecEnv([lambda: Monitor(env_fn(0))])
        _restore_tracks(self._tracks(), state and state["env_rngs"])
        if state is None:
            kwargs = dict(overrides or {})
            if algo in NOISY:
                act_dim = self.vec_env.action_space.shape[0]
                kwargs["action_noise"] = NormalActionNoise(
                    np.zeros(act_dim), np.full(act_dim, ACTION_NOISE_SIGMA)
                )
            # SB3 seeds the env it is built with, whose first reset would then drive track
            # `seed`; the training env is set afterwards, so every track is TrainingTracks'
            # (the same sequence as Run's first env).
            probe = DummyVecEnv([lambda: Monitor(env_fn(0))])
            self.model = cls("MlpPolicy", probe, seed=seed, device="cpu", **kwargs)
            self.model.set_env(self.vec_env)
            probe.close()
        else:
            # Loaded without an env, which SB3's load would seed (as above), then given it.
            self.model = cls.load(io.BytesIO(state["model"]), device="cpu")
            self.model.set_env(self.vec_env)
            if "replay" in state:
                self.model.load_replay_buffer(io.BytesIO(state["replay"]))
            self.model.action_space.np_random.bit_generator.state = state["action_space_rng"]
            self._restore_common(state)
        self.off_policy = hasattr(self.model, "replay_buffer")

    def _tracks(self) -> list[TrainingTracks]:
        return _track_wrappers(self.vec_env.envs[0])

    @property
    def env_steps(self) -> int:
        return int(self.model.num_timesteps)

    @property
    def gradient_steps(self) -> int:
        return int(self.model._n_updates)

    def recent_return(self) -> float | None:
        buffer = self.model.ep_info_buffer
        return float(np.mean([e["r"] for e in buffer])) if buffer else None

    def policy(self, obs: np.ndarray) -> np.ndarray:
        return self.model.predict(np.asarray(obs, dtype=np.float32), deterministic=True)[0]

    def _learn(self, steps: int) -> None:
        self.model.learn(steps, callback=_sb3_callback(self), reset_num_timesteps=False)

    def _library_state(self) -> dict[str, Any]:
        # SB3 saves to paths (its writers close file objects), so through a temporary folder.
        with tempfile.TemporaryDirectory() as tmp:
            self.model.save(Path(tmp) / "model.zip")
            state = {"model": (Path(tmp) / "model.zip").read_bytes()}
            if self.off_policy:
                self.model.save_replay_buffer(Path(tmp) / "replay.pkl")
                state["replay"] = (Path(tmp) / "replay.pkl").read_bytes()
        state["action_space_rng"] = self.model.action_space.np_random.bit_generator.state
        return state

    def policy_state(self) -> dict[str, Any]:
        with tempfile.TemporaryDirectory() as tmp:
            self.model.save(Path(tmp) / "model.zip")
            return {"algo": self.algo, "model": (Path(tmp) / "model.zip").read_bytes()}

    def close(self) -> None:
        self.vec_env.close()


def _sb3_callback(peer: SB3Peer) -> Any:
    """A ``BaseCallback`` that counts episodes and calls the peer's safe points."""
    from stable_baselines3.common.callbacks import BaseCallback

    class PeerCallback(BaseCallback):
        def _on_rollout_start(self) -> None:
            if peer.off_policy:  # the previous step is stored and trained on
                peer._safe_point()

        def _on_step(self) -> bool:
            peer.episodes += int(np.sum(self.locals["dones"]))
            if peer.off_policy:
                return True
            last = peer.env_steps >= peer._total
            if last and self.locals["n_steps"] + 1 >= self.locals["n_rollout_steps"]:
                return True  # a full rollout: PPO learns from it, then _on_training_end evaluates
            peer._safe_point()
            return not last  # PPO would otherwise drive on to its rollout's end

        def _on_training_end(self) -> None:
            peer._safe_point()

    return PeerCallback()


class RslRlPeer(Peer):
    """rsl-rl-lib's PPO through its ``OnPolicyRunner`` on ``num_envs`` training envs.

    Evaluated after the PPO update of each iteration (``num_envs * num_steps_per_env`` env
    steps, 192 by default) that reaches the interval, from the runner's iteration callbacks;
    checkpoints are the runner's own save/load (networks, optimizer, adaptive learning rate,
    iteration), so a resume continues at the next iteration. The budget is rounded up to
    whole iterations. rsl-rl's own logging stays off (no log_dir): the run's TensorBoard has
    the evaluations."""

    def __init__(
        self,
        env_fn: EnvFn,
        seed: int,
        overrides: dict[str, Any] | None = None,
        state: dict[str, Any] | None = None,
    ) -> None:
        from rsl_rl.runners import OnPolicyRunner

        from agents.rsl_rl_env import RslRlVecEnv

        super().__init__("rsl_rl_ppo", seed, overrides)
        self.train_cfg = self.settings["train_cfg"]
        n = self.settings["num_envs"]
        envs = gym.vector.SyncVectorEnv(
            [functools.partial(env_fn, k) for k in range(n)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        self._track_list = [t for e in envs.envs for t in _track_wrappers(e)]
        _restore_tracks(self._track_list, state and state["env_rngs"])
        _seed_everything(seed)
        self.vec_env = RslRlVecEnv(envs)  # resets: the first tracks are drawn here
        with redirect_stdout(io.StringIO()):  # it prints both networks
            self.runner = OnPolicyRunner(
                self.vec_env, copy.deepcopy(self.train_cfg), log_dir=None, device="cpu"
            )
        self.runner.iteration_callbacks.append(lambda runner, it, losses, stats: self._safe_point())
        self._steps_per_iteration = n * self.train_cfg["num_steps_per_env"]
        if state is not None:
            self.runner.load(io.BytesIO(state["runner"]), map_location="cpu")
            self.vec_env.episodes = state["episodes"]
            self.vec_env.recent_returns.extend(state["recent_returns"])
            self._restore_common(state)

    def _tracks(self) -> list[TrainingTracks]:
        return self._track_list

    @property
    def iterations(self) -> int:
        it = self.runner.current_learning_iteration
        return 0 if it is None else it + 1

    @property
    def env_steps(self) -> int:
        return self.iterations * self._steps_per_iteration

    @property
    def gradient_steps(self) -> int:
        alg = self.runner.alg
        return self.iterations * alg.num_learning_epochs * alg.num_mini_batches

    @property
    def episodes(self) -> int:
        return self.vec_env.episodes if hasattr(self, "vec_env") else 0

    @episodes.setter
    def episodes(self, value: int) -> None:
        if hasattr(self, "vec_env"):
            self.vec_env.episodes = value

    def recent_return(self) -> float | None:
        returns = self.vec_env.recent_returns
        return float(np.mean(returns)) if returns else None

    def policy(self, obs: np.ndarray) -> np.ndarray:
        return _actor_policy(self.runner.alg.get_policy())(obs)

    def _learn(self, steps: int) -> None:
        self.runner.learn(math.ceil(steps / self._steps_per_iteration))

    def _library_state(self) -> dict[str, Any]:
        buffer = io.BytesIO()
        self.runner.save(buffer)  # torch.save of the runner's checkpoint dict
        return {"runner": buffer.getvalue(), "recent_returns": list(self.vec_env.recent_returns)}

    def policy_state(self) -> dict[str, Any]:
        return {
            "algo": self.algo,
            "train_cfg": self.train_cfg,
            "obs_dim": int(self.vec_env.envs.single_observation_space.shape[0]),
            "act_dim": self.vec_env.num_actions,
            "actor": self.runner.alg.get_policy().state_dict(),
        }

    def close(self) -> None:
        self.vec_env.close()


def _actor_policy(actor: torch.nn.Module) -> Policy:
    """The deterministic (mean) output of an rsl-rl actor as a batched numpy policy."""
    from tensordict import TensorDict

    from agents.rsl_rl_env import OBS_GROUP

    def policy(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        with torch.no_grad():
            return actor(TensorDict({OBS_GROUP: x}, batch_size=[len(x)])).numpy()

    return policy


# ---------------------------------------------------------------------------------- API
def build_peer(
    algo: str,
    env_fn: EnvFn,
    seed: int,
    overrides: dict[str, Any] | None = None,
    state: dict[str, Any] | None = None,
) -> Peer:
    """A new peer of ``algo`` on envs from ``env_fn`` or, with ``state`` (from
    ``Peer.state_dict``), the one that state was saved from, ready to go on training."""
    check_algo(algo)
    if algo == "rsl_rl_ppo":
        return RslRlPeer(env_fn, seed, overrides, state)
    return SB3Peer(algo, env_fn, seed, overrides, state)


def load_policy(state: dict[str, Any]) -> Policy:
    """The deterministic batched policy saved by ``Peer.policy_state``."""
    algo = state["algo"]
    check_algo(algo)
    if algo == "rsl_rl_ppo":
        from rsl_rl.utils import resolve_class
        from tensordict import TensorDict

        from agents.rsl_rl_env import OBS_GROUP

        cfg = state["train_cfg"]
        obs = TensorDict({OBS_GROUP: torch.zeros(1, state["obs_dim"])}, batch_size=[1])
        actor_class, actor_cfg = resolve_class(cfg["actor"])
        actor = actor_class(obs, cfg["obs_groups"], "actor", state["act_dim"], **actor_cfg)
        actor.load_state_dict(state["actor"])
        actor.eval()
        return _actor_policy(actor)
    cls = getattr(import_sb3(), SB3_ALGOS[algo])
    model = cls.load(io.BytesIO(state["model"]), device="cpu")
    return lambda obs: model.predict(np.asarray(obs, dtype=np.float32), deterministic=True)[0]
