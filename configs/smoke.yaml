# An end-to-end run of every stage kind in well under a minute: the whole pipeline, none of
# the learning. Used by the tests: `curriculum run configs/smoke.yaml --run-dir /tmp/smoke`.
name: smoke
seed: 0
layout:
  observe_speed: true
  speed_obs_range: [0, 150]
  lookahead: [20]
agent:
  batch_size: 64
  buffer_size: 2000
  warmup_steps: 300
  min_gradient_steps: 50
eval:
  every_steps: 300
  episodes: 2
stages:
  - name: fixed_speed
    kind: fixed_speed
    max_episode_steps: 150
    max_steps: 600
  - name: sampled_speed
    kind: sampled_speed
    max_episode_steps: 150
    max_steps: 300
    # Promotes at its first evaluation: exercises the criteria path.
    criteria: [{metric: avg_reward_per_step, op: ">=", value: -100000}]
  - name: masked_acceleration
    kind: masked_acceleration
    # Other weights than the next stage's, so its relabel changes every stored reward.
    task: {speed_range: [30, 60], speed_change_prob: 0.02, stall_penalty: 0,
           reward_weights: {gas: 0, brake: 0, speed: 0, low_speed: 0}}
    max_episode_steps: 150
    max_steps: 300
    entry: {replay: clear}
    learner: {n_step: 3}         # exercises n-step targets; carried into the next stage
  - name: full_acceleration
    kind: full_acceleration
    task: {stall_penalty: 0}
    max_episode_steps: 150
    max_steps: 300
    entry:
      replay: relabel
      warm_start: {target: speed_controller, gradient_steps: 50, critic_steps: 50}
      evaluate: true
    learner: {reward_offset: 20}
    bc: {alpha: 2.5, reference: speed_controller}
