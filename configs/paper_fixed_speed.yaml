# Table 1 of the paper: steering at a constant wheel speed of 50 rad/s, TD3 as the authors ran
# it (every agent default is theirs: 100-100 networks, 3 envs, the iteration schedule, the
# noise and tau reductions). `curriculum run configs/paper_fixed_speed.yaml`
name: paper_fixed_speed
seed: 0
eval:
  every_steps: 3000   # fine enough to time "steps until reward/step >= 9.8, none off road"
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50}
    max_steps: 60000
