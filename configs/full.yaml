# Racing at the car's limit: gas and brake (as speed commands) and steering learned together from
# scratch for lap time, with a price on the line that the evaluations set. One stage: the
# steering stages before it (configs/three_stage.yaml) were cut on 2026-12-25, when this stage
# alone held every goal of issue 49 on five seeds of test set 25 and the three stages missed the
# 10% goal (docs/results.md, "The racing config"; docs/experiments.md, 2026-12-25, "The tau
# reduction in whole runs, and the last stage alone with the price").
# `curriculum run configs/full.yaml`; docs/architecture.md says what each option does.
name: full
seed: 0
layout:
  observe_speed: true
  speed_obs_range: [0, 150]     # wheel speed, rad/s
  # Heading change this far ahead (world units): about (100^2 - 50^2) / (2 x 190) = 20 from the
  # car's top 100 units/s to 50 at the braking the near-limit anchor was tuned to (190
  # units/s^2), and 7 from 110 to 50 rad/s (`python benchmarks/braking_distance.py`).
  lookahead: [5, 10, 20, 40]
agent:
  reward_offset: 17             # centre (~10) + progress (~0.7 a step at 66 rad/s, x10);
                                # centre_abs takes ~0.7 of it at speed
  mirror_symmetry: actor        # no steering bias on the centre line
  reward_shaping: {centre_abs: 1}  # the critics also see -|cte_n|
  exploration_noise: 0.05       # the paper's 0.01 -> 0.005 explores too little to steer
  noise_reduction: null
  n_step: 10                    # 10-step critic targets (0.2 s)
  actor_preactivation: 0        # no pre-tanh penalty: the commands may saturate
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: full_acceleration
    kind: full_acceleration
    task:
      # Lap time: 10 x the world units advanced along the centre line, plus the steering
      # terms; the paper's acceleration terms are off (docs/architecture.md, "Learning where
      # to be fast"). centre_abs pays -15 |cte| / 7 a step: the paper's centre term (10 -
      # (cte / 7)^2) costs a car 3 units off the line 0.2 a step, too little against what
      # speed earns (docs/experiments.md, 2026-12-17, "Keeping the line at speed"; 15, not 10:
      # 2026-12-24, "The speed commands' ceiling").
      reward_weights: {centre: 1, centre_abs: 15, oscillation: 1, off_road: 1, progress: 10,
                       gas: 0, brake: 0, speed: 0, low_speed: 0}
      optimal_speed: 0.445         # the speed command's resting point, 66 rad/s (see below)
      stall_penalty: 0
      stall_timeout: 100           # 2 s below the low-speed threshold ends the episode
    # 220,000 steps, the three-stage curriculum's whole budget; the stage runs all of it and is
    # judged on its lap time. Its learning rates stay as they start: falling to a tenth over it
    # made no measurable difference on test set 26 (docs/experiments.md, 2026-12-25, "Test set
    # 26").
    max_steps: 220000
    min_steps: 220000
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: lap_completion_rate, op: ">=", value: 1.0}
      # The goal is 0.45 on tracks the choice never saw; picks moved by up to +0.06 from the
      # evaluation tracks to test tracks (docs/experiments.md, 2026-12-25).
      - {metric: avg_cte, op: "<=", value: 0.45}
      # 2 world units inside the road's edge (7 from the centre line): without it a pick came
      # within 0.2 of the edge and left the road on a test track (2026-12-17).
      - {metric: max_cte, op: "<=", value: 5.0}
    # A price on the line that the evaluations set (a Lagrange multiplier): after each, the
    # critics' weight on centre_abs grows by 5 x (avg CTE / 0.40 - 1), within +0..45, so it
    # rises only while the car drives off the line, and falls back once it holds it. 0.40 is
    # 0.05 under the criterion (docs/experiments.md, 2026-12-25, "The last stage at 180,000
    # steps", its third variant).
    price: {metric: avg_cte, target: 0.40, step: 5, max_weight: 45}
    # Gas and brake are commands to a target wheel speed, which the speed controller follows:
    # each step it moves by 12 * (gas - brake) rad/s and relaxes by a tenth of its gap to
    # 66 rad/s. One command then counts for ~10 steps, not one (docs/experiments.md,
    # 2026-12-16, "Gas and brake as speed commands"), and full gas holds 66 + 12 / 0.1 = 186
    # rad/s, the car's top speed (100 units/s; 2026-12-24, "The speed commands' ceiling").
    speed_command: {rate: 12, leak: 0.1, speed_range: [40, 190]}
    entry:
      replay: keep                 # the first stage: an empty buffer
      evaluate: true               # the untrained actor, a candidate for the hand-over
    hand_over:
      weights: best                # most criteria met, then fewest off road, then reward
                                   # per step, which grows with speed under this reward
      # The commands swing from one evaluation to the next between fast laps off the line and
      # slow ones on it. When the actor's evaluation misses a criterion, a moving average of
      # its weights over ~10,000 gradient steps, which swings less, is evaluated on the same
      # tracks too, and the hand-over takes whichever scored best (docs/experiments.md,
      # 2026-12-18, "The actor's average as a fallback").
      actor_average: 10000
      average_role: fallback
      # A would-be best is driven on 10 more evaluation tracks (1e9+10..19) and kept only if it
      # still scores above the best over all 20 (docs/experiments.md, 2026-12-22).
      confirm_episodes: 10
    learner:
      # The commands explore in stretches of about a second (Ornstein-Uhlenbeck, std 0.15),
      # the steering step by step, both scaling the agent's exploration_noise.
      exploration_noise_scale: [1, 6, 6]
      exploration_noise_correlation: [0, 0.98, 0.98]
