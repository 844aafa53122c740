# Issue 49 probe (2026-12-24, docs/experiments.md "Speed levels at racing speeds, a first probe"):
# benchmarks/probes/racing_levels_a.yaml with the last stage's budget doubled, 120,000 steps.
name: racing_levels_b
seed: 0
layout:
  observe_speed: true
  speed_obs_range:
  - 0
  - 200
  lookahead:
  - 5
  - 10
  - 20
  - 40
  - 60
agent:
  reward_offset: 10
  mirror_symmetry: actor
  reward_shaping:
    centre_abs: 1
  exploration_noise: 0.05
  noise_reduction: null
  n_step: 10
  lr_final_fraction: 0.1
  actor_preactivation: 0.01
eval:
  every_steps: 3000
  episodes: 10
stages:
- name: fixed_speed
  kind: fixed_speed
  task:
    speed: 50
  max_steps: 40000
  min_steps: 6000
  criteria:
  - metric: off_road_episodes
    op: ==
    value: 0
  - metric: avg_reward_per_step
    op: '>='
    value: 9.6
  hand_over:
    weights: best
- name: sampled_speed
  kind: sampled_speed
  max_steps: 45000
  min_steps: 6000
  criteria:
  - metric: off_road_episodes
    op: ==
    value: 0
  - metric: avg_reward_per_step
    op: '>='
    value: 9.8
  hand_over:
    weights: best
  speed_levels:
    ranges:
    - - 30
      - 75
    - - 30
      - 85
    - - 30
      - 92
    advance:
    - metric: off_road_episodes
      op: ==
      value: 0
    - metric: avg_reward_per_step
      op: '>='
      value: 9.6
- name: masked_acceleration
  kind: masked_acceleration
  task:
    speed_change_prob: 0.005
    reward_weights:
      gas: 0
      brake: 0
      speed: 0
      low_speed: 0
    optimal_speed: 0.406
    stall_penalty: 0
    stall_timeout: 100
  max_steps: 80000
  min_steps: 6000
  criteria:
  - metric: off_road_episodes
    op: ==
    value: 0
  - metric: avg_cte
    op: <=
    value: 0.45
  entry:
    replay: clear
    freeze_actor_steps: 6000
    evaluate: true
  hand_over:
    weights: best
  learner:
    n_step: 25
  speed_levels:
    ranges:
    - - 50
      - 90
    - - 50
      - 100
    - - 50
      - 110
    advance:
    - metric: off_road_episodes
      op: ==
      value: 0
    - metric: avg_cte
      op: <=
      value: 0.45
- name: full_acceleration
  kind: full_acceleration
  task:
    reward_weights:
      centre: 1
      centre_abs: 10
      oscillation: 1
      off_road: 1
      progress: 10
      gas: 0
      brake: 0
      speed: 0
      low_speed: 0
    optimal_speed: 0.406
    stall_penalty: 0
    stall_timeout: 100
  max_steps: 120000
  min_steps: 120000
  criteria:
  - metric: off_road_episodes
    op: ==
    value: 0
  - metric: lap_completion_rate
    op: '>='
    value: 1.0
  - metric: avg_cte
    op: <=
    value: 0.45
  - metric: max_cte
    op: <=
    value: 5.0
  speed_command:
    rate: 5
    leak: 0.05
    speed_range:
    - 40
    - 185
  entry:
    replay: relabel
    warm_start:
      target: speed_controller
      gradient_steps: 2000
      critic_steps: 5000
    evaluate: true
    freeze_actor_steps: 12000
  hand_over:
    weights: best
    actor_average: 10000
    average_role: fallback
    confirm_episodes: 10
  learner:
    tau: 0.005
    reward_offset: 17
    exploration_noise: 0.05
    exploration_noise_scale:
    - 1
    - 6
    - 6
    exploration_noise_correlation:
    - 0
    - 0.98
    - 0.98
    n_step: 1
    actor_preactivation: 0
  bc:
    alpha: 0.1
    reference: speed_controller
    actions: steer
