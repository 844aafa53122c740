# Table 2's task (per-episode speed drawn uniformly from [10, 80] rad/s, speed observed) with
# the learner changes of configs/fixed_speed.yaml. `curriculum run configs/sampled_speed.yaml`
name: sampled_speed
seed: 0
agent:
  reward_offset: 10
  mirror_symmetry: actor        # see configs/fixed_speed.yaml
  reward_shaping: {centre_abs: 1}
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: sampled_speed
    kind: sampled_speed
    task: {speed_range: [10, 80], speed_distribution: uniform}
    max_steps: 60000
    hand_over: best              # see configs/fixed_speed.yaml
