# An end-to-end run in well under a minute: every part of the pipeline, none of the learning.
# Used by the tests; `curriculum run configs/smoke.yaml --run-dir /tmp/smoke`.
name: smoke
seed: 0
agent:
  batch_size: 64
  buffer_size: 2000
  warmup_steps: 300
  min_gradient_steps: 50
eval:
  every_steps: 600
  episodes: 2
stages:
  - name: fixed_speed
    kind: fixed_speed
    max_episode_steps: 200
    max_steps: 1200
