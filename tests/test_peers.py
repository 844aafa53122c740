"""Peers (agents/peers.py, curriculum/experiments/peers.py): SB3's TD3/SAC/PPO/DDPG and rsl-rl's PPO
on a tiny single-stage task; the run-dir contract, the hand-over, resume, the rsl-rl adapter."""

import functools
import importlib.metadata
import json
import os
import signal
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from agents.peers import (
    PEER_ALGOS,
    PeerError,
    import_sb3,
    peer_settings,
    rsl_rl_ppo_config,
)
from agents.rsl_rl_env import RslRlVecEnv
from curriculum.checkpoint import load_checkpoint
from curriculum.cli import main
from curriculum.config import dump_config, load_config, parse_config
from curriculum.evaluate import TEST_SEED, EvalTarget, final_test
from curriculum.experiments.peers import train_peer
from curriculum.scheduler import selection_score
from tasks.evaluation import EVAL_SEED_BASE, TrainingTracks, make_env

BUDGET, EVERY = 200, 100
TINY = {
    "name": "tiny",
    "seed": 0,
    "eval": {"every_steps": EVERY, "episodes": 2, "plot": False},
    "stages": [
        {
            "name": "fixed_speed",
            "kind": "fixed_speed",
            "task": {"speed": 50},
            "max_episode_steps": 100,
            "max_steps": BUDGET,
            "hand_over": {"weights": "best"},
        }
    ],
}
# Test-only overrides, the shipped settings being the libraries' defaults: PPO's 2,048-step
# rollout would never end within the budget, and a small replay buffer keeps the off-policy
# checkpoints small (the default 1e6 transitions are 32 MB). SB3's learning_starts (100)
# already fits the budget.
OVERRIDES = {
    "sb3_td3": {"buffer_size": 10_000},
    "sb3_sac": {"buffer_size": 10_000},
    "sb3_ddpg": {"buffer_size": 10_000},
    "sb3_ppo": {"n_steps": 64},
    "rsl_rl_ppo": None,
}
RSL_STEPS = 8 * 24  # env steps of one rsl-rl iteration at the example config


def tiny(**stage) -> object:
    data = json.loads(json.dumps(TINY))
    data["stages"][0].update(stage)
    return parse_config(data)


def eval_steps(algo: str, budget: int = BUDGET) -> list[int]:
    """Env steps at which a run of the tiny config evaluates."""
    if algo != "rsl_rl_ppo":
        return list(range(EVERY, budget + 1, EVERY))
    steps, out, next_eval = 0, [], EVERY
    while steps < budget:
        steps += RSL_STEPS
        if steps >= next_eval or steps >= budget:
            out.append(steps)
            next_eval = (steps // EVERY + 1) * EVERY
    return out


@pytest.fixture(scope="module", params=PEER_ALGOS)
def peer_run(request, tmp_path_factory):
    algo = request.param
    run_dir = tmp_path_factory.mktemp(algo) / "run"
    torch.manual_seed(123)  # a peer must not depend on the global RNG it finds
    seen = []
    status = train_peer(algo, tiny(), run_dir, progress=seen.append, overrides=OVERRIDES[algo])
    return algo, run_dir, status, seen


def test_peer_writes_the_run_dir_contract(peer_run):
    algo, run_dir, status, seen = peer_run
    assert status == "finished"
    assert load_config(run_dir / "config.yaml") == tiny()
    peer = json.loads((run_dir / "peer.json").read_text())
    library = "rsl-rl-lib" if algo == "rsl_rl_ppo" else "stable-baselines3"
    assert peer["algo"] == algo
    assert peer["library"] == f"{library} {importlib.metadata.version(library)}"
    assert peer["settings"] == peer_settings(algo, 0, OVERRIDES[algo])

    state = json.loads((run_dir / "state.json").read_text())
    steps = eval_steps(algo)
    assert state["status"] == "finished" and state["run"] == "tiny" and state["algo"] == algo
    assert state["stage"] == "fixed_speed" and state["stage_budget"] == BUDGET
    assert state["env_steps"] == state["stage_steps"] == steps[-1]
    assert state["elapsed_s"] > 0 and state["episodes"] > 0
    # Each library's own count: one step per env step after SB3's learning_starts (100); SB3
    # PPO 10 epochs per full 64-step rollout; rsl-rl 5 epochs x 4 mini-batches per iteration.
    updates = {"sb3_ppo": BUDGET // 64 * 10, "rsl_rl_ppo": len(steps) * 20}.get(algo, BUDGET - 100)
    assert state["gradient_steps"] == updates
    assert "per_episode" not in state["last_eval"]
    assert [h["stage_steps"] for h in state["history"]] == steps
    assert state["completed_stages"][0]["stage"] == "fixed_speed"

    # Run's progress keys, with the steps counting up to the budget.
    assert set(seen[-1]) == {
        "stage",
        "stage_index",
        "stages",
        "stage_steps",
        "stage_budget",
        "env_steps",
        "episodes",
        "gradient_steps",
        "recent_return",
        "last_eval",
        "elapsed_s",
    }
    progress_steps = [p["env_steps"] for p in seen]
    assert progress_steps == sorted(progress_steps) and progress_steps[-1] == steps[-1]

    # TensorBoard: every numeric metric under eval/ at the env step, as Run logs them.
    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    for key in ("avg_cte", "avg_reward_per_step", "off_road_episodes", "cte_variance"):
        for tag in (f"eval/{key}", f"eval_fixed_speed/{key}"):
            logged = [(e.step, e.value) for e in events.Scalars(tag)]
            expected = [(h["stage_steps"], h["metrics"][key]) for h in state["history"]]
            assert [s for s, _ in logged] == [s for s, _ in expected]
            np.testing.assert_allclose([v for _, v in logged], [v for _, v in expected], 1e-6)

    names = {p.name for p in (run_dir / "checkpoints").iterdir()}
    assert {"latest.pt", "fixed_speed.best.pt", "fixed_speed.pt"} <= names
    latest = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert latest["status"] == "finished" and latest["peer"]["algo"] == algo
    assert ("replay" in latest["peer"]) == (algo in ("sb3_td3", "sb3_sac", "sb3_ddpg"))


def test_peer_hands_over_its_best_evaluation(peer_run, tmp_path):
    algo, run_dir, _, _ = peer_run
    config = tiny()
    history = json.loads((run_dir / "state.json").read_text())["history"]
    scores = [selection_score(h["metrics"], config.stages[0]) for h in history]
    # As Run: the first evaluation with the highest score, unless the last one ties it.
    best = history[scores.index(max(scores))]
    handed = history[-1] if scores[-1] == max(scores) else best
    seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + 2))

    target = EvalTarget.open(run_dir)
    assert "fixed_speed.pt" in target.label and algo in target.label
    metrics, _ = target.evaluate(seeds)  # deterministic: the recorded evaluation exactly
    for key in ("avg_reward", "avg_cte", "cte_variance", "off_road_episodes"):
        assert metrics[key] == pytest.approx(handed["metrics"][key], rel=1e-9), key
    handed_json = json.loads((run_dir / "eval" / "fixed_speed.json").read_text())
    assert handed_json["stage_steps"] == handed["stage_steps"]

    best_metrics, _ = EvalTarget.open(run_dir, best=True).evaluate(seeds)
    assert best_metrics["avg_reward"] == pytest.approx(best["metrics"]["avg_reward"], rel=1e-9)

    result = final_test(run_dir)
    assert result["seeds"] == [TEST_SEED, TEST_SEED + 1]
    assert json.loads((run_dir / "final_test.json").read_text())["avg_cte"] == result["avg_cte"]
    assert "fixed_speed.pt" in result["source"]

    out = tmp_path / "eval.json"
    assert main(["eval", str(run_dir), "--episodes", "2", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["avg_reward"] == pytest.approx(metrics["avg_reward"])


@pytest.mark.parametrize("algo", ["sb3_td3", "sb3_ppo", "rsl_rl_ppo"])
def test_peer_resumes_from_its_latest_checkpoint(algo, tmp_path):
    run_dir = tmp_path / "run"
    budget = 2 * RSL_STEPS if algo == "rsl_rl_ppo" else BUDGET
    config = tiny(max_steps=budget)
    first = eval_steps(algo, budget)[0]

    def stop_after_first_eval(info):
        if info["last_eval"] is not None:
            os.kill(os.getpid(), signal.SIGTERM)  # as a scheduler would

    status = train_peer(algo, config, run_dir, stop_after_first_eval, overrides=OVERRIDES[algo])
    assert status == "interrupted"
    state = json.loads((run_dir / "state.json").read_text())
    assert state["status"] == "interrupted" and first <= state["env_steps"] < budget
    stopped = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert stopped["status"] == "running"
    episodes = state["episodes"]

    with pytest.raises(PeerError, match="another config"):
        train_peer(algo, tiny(max_steps=budget + 100), run_dir, overrides=OVERRIDES[algo])

    seen = []
    assert train_peer(algo, config, run_dir, seen.append, overrides=OVERRIDES[algo]) == "finished"
    # It went on from the checkpoint's step count: no step before it, no evaluation repeated.
    assert min(p["env_steps"] for p in seen) >= state["env_steps"]
    final = json.loads((run_dir / "state.json").read_text())
    assert final["env_steps"] == eval_steps(algo, budget)[-1]
    assert [h["stage_steps"] for h in final["history"]] == eval_steps(algo, budget)
    assert final["episodes"] >= episodes
    assert final["elapsed_s"] > state["elapsed_s"]
    # A finished run is returned as it is.
    assert train_peer(algo, config, run_dir, overrides=OVERRIDES[algo]) == "finished"


@pytest.mark.parametrize("algo", ["sb3_ppo", "rsl_rl_ppo"])
def test_peer_runs_are_reproducible_from_the_seed(algo, tmp_path):
    def history(name, seed=0, plot=False):
        config = tiny()
        config = config.model_copy(
            update={"seed": seed, "eval": config.eval.model_copy(update={"plot": plot})}
        )
        torch.manual_seed(len(name))  # whatever the global RNG was, the seed decides
        train_peer(algo, config, tmp_path / name, overrides=OVERRIDES[algo])
        state = json.loads((tmp_path / name / "state.json").read_text())
        return [h["metrics"]["avg_reward"] for h in state["history"]]

    # Drawing the evaluated laps (eval.plot) changes nothing but TensorBoard's images.
    assert history("a") == history("bb", plot=True)
    events = EventAccumulator(str(tmp_path / "bb" / "tb"))
    events.Reload()
    assert [e.step for e in events.Images("eval/lap")] == eval_steps(algo)
    assert history("c", seed=1) != history("a")


def test_sb3_ppo_learns_from_a_rollout_that_ends_at_the_budget(tmp_path):
    config = tiny(hand_over={"weights": "last"}, max_steps=256)
    assert train_peer("sb3_ppo", config, tmp_path, overrides={"n_steps": 128}) == "finished"
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["gradient_steps"] == 2 * 10  # both rollouts, 10 epochs each
    assert [h["stage_steps"] for h in state["history"]] == [100, 200, 256]
    # The last evaluation is of the policy after the last update, the one handed over.
    metrics, _ = EvalTarget.open(tmp_path).evaluate([EVAL_SEED_BASE, EVAL_SEED_BASE + 1])
    last = state["history"][-1]["metrics"]
    assert metrics["avg_reward"] == pytest.approx(last["avg_reward"], rel=1e-9)


def test_cli_peer_trains_at_library_defaults(tmp_path, monkeypatch):
    config = tmp_path / "tiny.yaml"
    config.write_text(dump_config(tiny()))
    monkeypatch.chdir(tmp_path)
    # SB3 PPO at its defaults: 200 steps of its first 2,048-step rollout, never updated, but
    # evaluated, checkpointed and handed over all the same.
    assert main(["peer", "sb3_ppo", str(config), "--seed", "3"]) == 0
    run_dir = tmp_path / "runs" / "tiny_sb3_ppo_seed3"
    peer = json.loads((run_dir / "peer.json").read_text())
    assert peer["settings"] == {"device": "cpu", "seed": 3}  # nothing else set
    assert json.loads((run_dir / "state.json").read_text())["status"] == "finished"
    assert load_config(run_dir / "config.yaml").seed == 3


def test_shipped_settings_are_library_defaults():
    noise = {"class": "NormalActionNoise", "mean": 0.0, "sigma": 0.1}
    assert peer_settings("sb3_td3", 1) == {"device": "cpu", "seed": 1, "action_noise": noise}
    assert peer_settings("sb3_ddpg", 1) == {"device": "cpu", "seed": 1, "action_noise": noise}
    assert (
        peer_settings("sb3_sac", 1) == peer_settings("sb3_ppo", 1) == {"device": "cpu", "seed": 1}
    )
    rsl = peer_settings("rsl_rl_ppo", 1)
    assert rsl == {"device": "cpu", "seed": 1, "num_envs": 8, "train_cfg": rsl_rl_ppo_config()}
    assert rsl["train_cfg"]["algorithm"] == {"class_name": "PPO"}  # PPO's own defaults


def test_multi_stage_config_is_refused(tmp_path, capsys, smoke):
    with pytest.raises(PeerError, match="4 stages.*single-stage config"):
        train_peer("sb3_td3", smoke.config(), tmp_path / "run")
    assert not (tmp_path / "run").exists()
    assert main(["peer", "sb3_sac", str(smoke.path), "--run-dir", str(tmp_path / "run")]) == 2
    assert "single-stage config" in capsys.readouterr().err
    with pytest.raises(PeerError, match="unknown peer algorithm 'a2c'"):
        train_peer("a2c", tiny(), tmp_path / "run")


def test_missing_sb3_gives_the_install_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import fails as if absent
    with pytest.raises(PeerError, match=r'pip install -e "\.\[peers\]"'):
        import_sb3()
    config = tmp_path / "tiny.yaml"
    config.write_text(dump_config(tiny()))
    assert main(["peer", "sb3_td3", str(config), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[peers]"' in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------- rsl-rl adapter
def test_rsl_rl_adapter_steps_resets_and_times_out():
    short = functools.partial(make_env, {"speed": 50}, max_episode_steps=5)
    long = functools.partial(make_env, {"speed": 50}, max_episode_steps=2000)
    envs = gym.vector.SyncVectorEnv(
        [lambda: TrainingTracks(short(), 7), lambda: TrainingTracks(long(), 8)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    env = RslRlVecEnv(envs)
    assert (env.num_envs, env.num_actions, env.max_episode_length) == (2, 1, 5)
    obs = env.get_observations()
    assert obs["policy"].shape == (2, 2) and obs["policy"].dtype == torch.float32

    # The same tracks, driven alone: env 0 straight ahead for its 5 steps, then a new track.
    rng = np.random.default_rng(7)
    first, second = (int(rng.integers(EVAL_SEED_BASE)) for _ in range(2))
    alone = short()
    expected, _ = alone.reset(seed=first)
    np.testing.assert_array_equal(obs["policy"][0].numpy(), expected)
    rewards0 = []
    actions = torch.tensor([[0.0], [1.0]])  # env 1 steers full right until it leaves the road
    for t in range(1, 6):
        obs, rewards, dones, extras = env.step(actions)
        expected, reward, terminated, truncated, _ = alone.step(np.zeros(1, np.float32))
        rewards0.append(reward)
        assert rewards.shape == (2,) and rewards.dtype == torch.float32
        assert dones.shape == (2,) and dones.dtype == torch.long
        assert rewards[0].item() == pytest.approx(reward, rel=1e-6)
        assert bool(dones[0]) == (t == 5) == truncated and not terminated
        assert bool(extras["time_outs"][0]) == (t == 5)
        assert env.episode_length_buf[0].item() == (0 if t == 5 else t)
    # At the time-out: final_obs is the episode's last observation, obs the next track's first.
    np.testing.assert_allclose(extras["final_obs"]["policy"][0].numpy(), expected, rtol=1e-6)
    restart, _ = alone.reset(seed=second)
    np.testing.assert_array_equal(obs["policy"][0].numpy(), restart)
    assert env.episodes == 1 and env.recent_returns[0] == pytest.approx(sum(rewards0))

    # Env 1 leaves the road: done, and not a time-out (PPO must not bootstrap it).
    for _ in range(2000):
        obs, rewards, dones, extras = env.step(actions)
        if dones[1]:
            break
    assert dones[1] and not extras["time_outs"][1]
    assert abs(extras["final_obs"]["policy"][1, 1].item()) > 1.0  # |cte| / 7 past the edge
    assert abs(obs["policy"][1, 1].item()) < 0.5  # the new track's start, near the line
    assert rewards[1].item() < -900  # the off-road penalty
    env.close()
    alone.close()


def test_rsl_rl_adapter_needs_same_step_autoreset():
    envs = gym.vector.SyncVectorEnv([functools.partial(make_env, None, max_episode_steps=5)])
    with pytest.raises(ValueError, match="SAME_STEP"):
        RslRlVecEnv(envs)
    envs.close()


def test_peer_state_json_is_never_ahead_of_latest_pt(tmp_path, monkeypatch):
    # As Run (tests/test_resume.py): latest.pt is written before state.json, so a kill
    # between them never leaves state.json with an evaluation the resume does not have.
    from curriculum.experiments import peers

    seen = []
    write_state = peers._PeerRun._write_state

    def checked(self, *args, **kwargs):
        latest = self.paths.latest
        if latest.exists():
            saved = load_checkpoint(latest)
            seen.append((len(self.history), len(saved["history"])))
        write_state(self, *args, **kwargs)

    monkeypatch.setattr(peers._PeerRun, "_write_state", checked)
    algo = "sb3_td3"
    run_dir = tmp_path / "run"
    assert train_peer(algo, tiny(), run_dir, overrides=OVERRIDES[algo]) == "finished"
    assert len(seen) >= 2 and all(state == saved for state, saved in seen)
    # and the two agree on the time trained, which a resume goes on from
    state = json.loads((run_dir / "state.json").read_text())
    assert state["elapsed_s"] == load_checkpoint(run_dir / "checkpoints" / "latest.pt")["elapsed"]
