# Table 2 of the paper: a constant wheel speed drawn per episode from [10, 80] rad/s
# (uniformly, as the authors' code), the speed in the observation.
# `curriculum run configs/paper_sampled_speed.yaml`
name: paper_sampled_speed
seed: 0
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: sampled_speed
    kind: sampled_speed
    task: {speed_range: [10, 80], speed_distribution: uniform}
    max_steps: 60000
