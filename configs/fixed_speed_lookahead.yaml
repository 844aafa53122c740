# Table 1's task with one change to what the car sees: the heading change of the track 10, 30
# and 60 world units ahead, appended to the paper's [heading, cte]. Without it the policy
# cannot tell a bend from a straight until it is off the centre line, and learns a steady
# steering bias instead (the tracks turn mostly left). Agent and reward are the paper's.
# `curriculum run configs/fixed_speed_lookahead.yaml`
name: fixed_speed_lookahead
seed: 0
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50, lookahead: [10, 30, 60]}
    max_steps: 60000
