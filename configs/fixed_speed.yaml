# Table 1's task (the paper's environment, observation and reward at 50 rad/s) with this
# project's seven changes to the learner (evaluation stays in the paper's reward):
# - the critics see reward - 10, so they learn the differences between actions instead of
#   spending the budget climbing to the +10-a-step constant (agent.reward_offset);
# - the actor is mirror-symmetric (steering an odd function of heading error and CTE), so it
#   cannot hold the steering bias that left plain-MLP actors driving 1-2 units off the line;
# - the critics also see -|cte_n| a step (agent.reward_shaping): near the line the paper's
#   -cte_n^2 is too small a signal to steer precisely by (0.004 a step at 0.45 units);
# - discount 0.97 (the paper: 0.99): a steering correction pays off within a second (50
#   steps), and a shorter horizon gives the critics less bootstrapped noise to resolve it in;
# - the learning rates fall linearly to a tenth over the budget, so the final policy is not
#   carried off the precise steering it reached mid-run (agent.lr_final_fraction);
# - critic targets sum 10 steps (0.2 s) before bootstrapping (agent.n_step): near the line a
#   steering change shows in the reward only once the heading has moved the car, and with
#   one-step targets the critics' steering gradient there was noise; some seeds' actors then
#   learned to steer away from the line within 0.15 units of it and weaved (docs/experiments.md);
# - the run ends with the weights of its best evaluation on the tracks from 1e9 (fewest off
#   road, then reward per step) rather than its last (hand_over: best), since TD3's last
#   weights can have drifted from the best it found; report it on other tracks
#   (benchmarks/paper_tables.py tests on the tracks from 1_000_001_000).
# Everything else is TD3 as the authors ran it. `curriculum run configs/fixed_speed.yaml`
name: fixed_speed
seed: 0
agent:
  reward_offset: 10
  mirror_symmetry: actor
  reward_shaping: {centre_abs: 1}
  gamma: 0.97
  lr_final_fraction: 0.1
  n_step: 10
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50}
    max_steps: 60000
    hand_over: best
