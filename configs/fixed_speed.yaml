# Table 1's task: steering at a constant 50 rad/s in the paper's environment, observation and
# reward, with this project's learner changes (why each, and its probes:
# docs/architecture.md, "The learner's changes from the paper"). Evaluation stays in the
# paper's reward. `curriculum run configs/fixed_speed.yaml`
name: fixed_speed
seed: 0
agent:
  reward_offset: 10              # critics learn reward - 10: the differences between actions
  mirror_symmetry: actor         # steering odd in heading and CTE: no bias on the centre line
  # Critics also see -|cte_n| (-cte_n^2 is ~0 near the line), and leaving the road costs them
  # 680 + the offset's terminal value 323 = ~1010, the cliff before that value was added.
  reward_shaping: {centre_abs: 1, off_road: -0.32}
  gamma: 0.97                    # a steering correction pays off within a second
  lr_final_fraction: 0.1         # learning rates fall to a tenth: keep the precise steering
  n_step: 10                     # a steering change shows in the reward 0.2 s later
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50}
    max_steps: 60000
    # End with the best evaluation's weights (tracks from 1e9), not the last, which can have
    # drifted; report it on other tracks (`curriculum eval RUN --seed 1000001000`).
    hand_over: {weights: best}
