# The paper's Limitations-section plan as a four-stage curriculum:
# fixed-speed steering -> sampled speeds -> steering under real gas/brake physics with gas and
# brake masked (a speed-tracking controller drives them along a changing target speed) ->
# gas and brake unmasked. One layout for all stages, so every weight carries over.
#
# FIRST DRAFT: the stages, criteria and budgets below run end to end, but have not been tuned
# or measured over seeds yet (see docs/results.md for what has been measured).
# `curriculum run configs/full.yaml`
name: full
seed: 0
layout:
  observe_speed: true
  speed_obs_range: [0, 150]     # wheel speed, rad/s; the same scale in every stage
  lookahead: [10, 30, 60]       # heading change ahead: a driver who brakes must see the bend
agent:
  buffer_size: 100000
eval:
  every_steps: 5000
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50}
    max_steps: 30000
    min_steps: 9000
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_reward_per_step, op: ">=", value: 9.8}
  - name: sampled_speed
    kind: sampled_speed
    task: {speed_range: [20, 80]}
    max_steps: 30000
    min_steps: 9000
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_reward_per_step, op: ">=", value: 9.8}
  - name: masked_acceleration
    kind: masked_acceleration
    task:
      speed_range: [30, 75]
      speed_change_prob: 0.005     # a new target speed every 4 s on average
      # The agent only steers here: reward the steering terms only.
      reward_weights: {gas: 0, brake: 0, speed: 0, low_speed: 0}
    max_steps: 30000
    min_steps: 9000
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_cte, op: "<=", value: 0.6}
  - name: full_acceleration
    kind: full_acceleration
    exploration_noise: 0.05
    task:
      optimal_speed: 0.4           # about 60 rad/s: faster than the fixed-speed stage's 50
      stall_penalty: 0             # the car starts at rest: no -1000 per step while it speeds up
      reward_weights: {centre: 1, oscillation: 1, off_road: 1, gas: 0, brake: 0, speed: 1,
                       low_speed: 1}
    replay: relabel
    max_steps: 60000
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: lap_completion_rate, op: ">=", value: 1.0}
      - {metric: avg_cte, op: "<=", value: 0.5}
    patience: 2
