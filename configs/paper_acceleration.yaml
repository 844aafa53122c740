# Table 3 of the paper, the paper's own way: gas and brake learned from scratch together with
# steering, the published reward (including its gas/brake terms and low-speed penalties),
# the paper's observation [heading, cte, speed] and no curriculum. The step budget is
# configs/full.yaml's total, so the two compare side by side.
# `curriculum run configs/paper_acceleration.yaml`
name: paper_acceleration
seed: 0
eval:
  every_steps: 5000
  episodes: 10
stages:
  - name: full_acceleration
    kind: full_acceleration
    max_steps: 150000
