"""Learner throughput: gradient steps per second of this project's TD3 against Stable-Baselines3.

    pip install -e ".[peers]" && python benchmarks/td3_throughput.py   # about a minute, 2 cores
    python benchmarks/td3_throughput.py --threads 1 2   # adds 2-thread rows; slow, see below
    python benchmarks/td3_throughput.py --quick         # smoke check, seconds
    python benchmarks/td3_throughput.py --mirror-symmetry actor   # the configs' actor
    python benchmarks/td3_throughput.py --n-step 25   # ours with configs/full.yaml's n-step

Both sides do the same work per gradient step: sample a batch of 256 from a full buffer of
10,000 random transitions, update both critics (100-100), and every 2nd step the actor (100-100)
and all three target networks (tau 0.001, target noise 0.1 clipped at 0.25, lr 3e-4, gamma 0.99).

- ours: ``TD3.update(ReplayBuffer.sample(256, agent.sample_generator))`` in a Python loop; the
  buffer stores 7 raw reward terms per transition, as the curriculum runner's does.
- SB3: ``model.train(gradient_steps=N, batch_size=256)`` on a tiny Box env (obs (3,), actions
  Box(-1, 1, (act_dim,))); ``_setup_learn`` is called first so the logger ``train`` writes to
  exists, and the replay buffer's arrays are filled directly.
- ``--n-step N``: ours samples N-step returns instead
  (``ReplayBuffer.sample_n_step``), its buffer's rows linked as 3 envs' episodes of 1,000
  steps, the per-slot returns computed once as the trainer does per ``learn()`` call; SB3
  stays one-step, so the ratio includes what n-step sampling costs.

Blocks of ``--steps`` gradient steps are timed, alternating ours/SB3 (and which goes first), for
``--repeats`` rounds per row; medians are printed with the ratio ours/SB3 of the medians. Each row
fixes ``torch.set_num_threads`` for both. The default is 1 thread: on a shared 2-core machine
2 threads ran 3x to 20x slower than 1 for both learners, depending on the other load (the
layers are too small to split), so 2-thread rows can take minutes and say little.
SB3 is only a benchmark dependency (the ``bench`` extra); the package never imports it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

from agents.config import TD3Config
from agents.replay import ReplayBuffer
from agents.td3 import TD3
from tasks.rewards import TERM_NAMES

OBS_DIM = 3
NUM_TERMS = len(TERM_NAMES)  # what the curriculum runner's buffer stores
BATCH = 256
BUFFER = 10_000
HIDDEN = (100, 100)


class TinyBoxEnv(gym.Env):
    """Minimal continuous-control env: obs Box(-1, 1, (3,)), action Box(-1, 1, (act_dim,))."""

    def __init__(self, act_dim: int) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def random_transitions(act_dim: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.uniform(-1, 1, (BUFFER, OBS_DIM)).astype(np.float32),
        "action": rng.uniform(-1, 1, (BUFFER, act_dim)).astype(np.float32),
        "reward": rng.standard_normal(BUFFER).astype(np.float32),
        "terms": rng.standard_normal((BUFFER, NUM_TERMS)).astype(np.float32),
        "next_obs": rng.uniform(-1, 1, (BUFFER, OBS_DIM)).astype(np.float32),
        "terminated": (rng.random(BUFFER) < 0.01).astype(np.float32),
    }


class Ours:
    name = "ours"

    def __init__(
        self, act_dim: int, data: dict[str, np.ndarray], symmetry: str = "none", n_step: int = 1
    ) -> None:
        cfg = TD3Config(
            actor_hidden=HIDDEN,
            critic_hidden=HIDDEN,
            actor_lr=3e-4,
            critic_lr=3e-4,
            policy_delay=2,
            tau=0.001,
            policy_noise=0.1,
            noise_clip=0.25,
            batch_size=BATCH,
            buffer_size=BUFFER,
            mirror_symmetry=symmetry,
        )
        # The task's signs for [heading, cte, speed] and [steer, (gas, brake)].
        signs = ([-1.0, -1.0, 1.0], [-1.0] + [1.0] * (act_dim - 1))
        self.agent = TD3(OBS_DIM, act_dim, -1.0, 1.0, cfg, seed=0, mirror_signs=signs)
        self.buffer = ReplayBuffer(BUFFER, OBS_DIM, act_dim, NUM_TERMS)
        self.n_step = n_step
        if n_step == 1:
            self.buffer.add_batch(**data)
        else:  # three env streams, as the trainer adds them
            envs = 3
            for start in range(0, BUFFER, envs):
                rows = {k: v[start : start + envs] for k, v in data.items()}
                k = len(rows["reward"])
                ends = (start // envs) % 1000 == 999
                self.buffer.add_batch(**rows, stream=np.arange(k), episode_end=np.full(k, ends))
            # Once for many batches, as the trainer computes them per learn() call.
            self.returns = self.buffer.n_step_returns(
                n_step, 0.99, self.buffer.stored().reward - 10.0
            )

    def run(self, steps: int) -> None:
        agent, buffer, gen = self.agent, self.buffer, self.agent.sample_generator
        for _ in range(steps):
            if self.n_step == 1:
                agent.update(buffer.sample(BATCH, gen))
            else:
                agent.update(buffer.sample_n_step(BATCH, self.returns, gen))


class SB3:
    name = "SB3"

    def __init__(self, act_dim: int, data: dict[str, np.ndarray]) -> None:
        from stable_baselines3 import TD3 as SB3TD3

        self.model = SB3TD3(
            "MlpPolicy",
            TinyBoxEnv(act_dim),
            learning_rate=3e-4,
            buffer_size=BUFFER,
            batch_size=BATCH,
            tau=0.001,
            gamma=0.99,
            policy_delay=2,
            target_policy_noise=0.1,
            target_noise_clip=0.25,
            policy_kwargs=dict(net_arch=dict(pi=list(HIDDEN), qf=list(HIDDEN))),
            device="cpu",
            seed=0,
            verbose=0,
        )
        self.model._setup_learn(total_timesteps=1)  # creates the logger that train() records to
        rb = self.model.replay_buffer
        rb.observations[:, 0] = data["obs"]
        rb.actions[:, 0] = data["action"]
        rb.rewards[:, 0] = data["reward"]
        rb.next_observations[:, 0] = data["next_obs"]
        rb.dones[:, 0] = data["terminated"]
        rb.pos, rb.full = 0, True

    def run(self, steps: int) -> None:
        self.model.train(gradient_steps=steps, batch_size=BATCH)


def measure_row(
    act_dim: int, threads: int, steps: int, repeats: int, symmetry: str = "none", n_step: int = 1
) -> dict[str, list[float]]:
    torch.set_num_threads(threads)
    data = random_transitions(act_dim, seed=act_dim)
    learners = [Ours(act_dim, data, symmetry, n_step), SB3(act_dim, data)]
    for learner in learners:  # warm-up: allocator, first-call paths, Adam state
        learner.run(max(steps // 10, 10))
    rates: dict[str, list[float]] = {lr.name: [] for lr in learners}
    for r in range(repeats):
        for learner in learners if r % 2 == 0 else learners[::-1]:
            start = time.perf_counter()
            learner.run(steps)
            rates[learner.name].append(steps / (time.perf_counter() - start))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500, help="gradient steps per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks per learner and row")
    parser.add_argument("--threads", type=int, nargs="+", default=[1], help="torch threads")
    parser.add_argument("--act-dims", type=int, nargs="+", default=[1, 3], help="action sizes")
    parser.add_argument("--quick", action="store_true", help="100 steps x 3 repeats, 1 thread")
    parser.add_argument("--mirror-symmetry", choices=["none", "actor", "actor_critic"],
                        default="none", help="our agent's agent.mirror_symmetry")  # fmt: skip
    parser.add_argument("--n-step", type=int, default=1, help="our n-step returns (SB3: 1)")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.repeats, args.threads = 100, 3, [1]

    import stable_baselines3

    load = os.getloadavg()
    print(
        f"torch {torch.__version__}, stable-baselines3 {stable_baselines3.__version__}, "
        f"{os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    print(
        f"batch {BATCH}, buffer {BUFFER} random transitions, nets {HIDDEN}, obs_dim {OBS_DIM}; "
        f"median of {args.repeats} interleaved blocks of {args.steps} gradient steps; "
        f"our mirror_symmetry: {args.mirror_symmetry}, our n_step: {args.n_step}\n"
    )
    header = (
        f"{'act_dim':>7} {'threads':>7} {'ours steps/s':>13} {'SB3 steps/s':>12} {'ours/SB3':>9}"
    )
    print(header)
    print("-" * len(header))
    for threads in args.threads:
        for act_dim in args.act_dims:
            rates = measure_row(
                act_dim, threads, args.steps, args.repeats, args.mirror_symmetry, args.n_step
            )
            ours, sb3 = (statistics.median(rates[k]) for k in ("ours", "SB3"))
            print(f"{act_dim:>7} {threads:>7} {ours:>13.0f} {sb3:>12.0f} {ours / sb3:>8.2f}x")


if __name__ == "__main__":
    main()
