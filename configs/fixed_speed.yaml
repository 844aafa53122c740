# Table 1's task (the paper's environment, observation and reward at 50 rad/s) with this
# project's one change to the learner: the critics see reward - 10, so they learn the
# differences between actions instead of spending the budget climbing to the +10-a-step
# constant (agent.reward_offset; evaluation stays in the paper's reward). Everything else is
# TD3 as the authors ran it. `curriculum run configs/fixed_speed.yaml`
name: fixed_speed
seed: 0
agent:
  reward_offset: 10
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50}
    max_steps: 60000
