# The three-stage racing curriculum that configs/full.yaml was until 2026-12-25: steer at a
# fixed speed -> steer under a speed controller's gas and brake (masked) -> gas and brake of its
# own, for lap time. Kept to reproduce the ablation that cut its first two stages: with the price
# on the line, its last stage alone from scratch (configs/full.yaml) held every goal on test set
# 25 where this missed the 10% goal (docs/results.md; docs/experiments.md, 2026-12-25, "The tau
# reduction in whole runs, and the last stage alone with the price").
# `curriculum run configs/three_stage.yaml`; `--ablate last-alone` gives full.yaml's stage.
name: three_stage
seed: 0
layout:
  observe_speed: true
  speed_obs_range: [0, 150]     # wheel speed, rad/s; the same scale in every stage
  # Heading change this far ahead (world units): the last stage must see a bend in time to
  # brake, 7 units from 110 to 50 rad/s (`python benchmarks/braking_distance.py`), and about
  # (100^2 - 50^2) / (2 x 190) = 20 from the car's top 100 units/s to 50 at the braking the
  # near-limit anchor was tuned to (190 units/s^2).
  lookahead: [5, 10, 20, 40]
agent:
  reward_offset: 10             # critics learn reward - 10 (the steering reward is ~10 a step)
  mirror_symmetry: actor        # no steering bias on the centre line
  reward_shaping: {centre_abs: 1}  # the critics also see -|cte_n|
  exploration_noise: 0.05       # constant: the paper's 0.01 -> 0.005 explores too little to steer
  noise_reduction: null
  # The steering stages' learner, as configs/sampled_speed.yaml's: 10-step targets, learning
  # rates falling to a tenth over each stage, and a pre-tanh penalty that keeps the actor
  # from saturating. With them every stage of seeds 0-4 met its criteria (docs/experiments.md,
  # 2026-12-17), and the steering the last stage inherits keeps the line at speed.
  n_step: 10
  lr_final_fraction: 0.1
  actor_preactivation: 0.01
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50}
    max_steps: 40000
    min_steps: 6000
    # On the road and steering near the line, at 9.6, not 9.8: three of ten seeds held
    # 9.58-9.78 from their first evaluation to the budget, 34,000 steps for nothing
    # (docs/experiments.md, 2026-12-24, "The fixed-speed stage's bar").
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_reward_per_step, op: ">=", value: 9.6}
    hand_over: {weights: best}
  - name: masked_acceleration
    kind: masked_acceleration
    task:
      # Around the last stage's 66 rad/s; up to 75, seed 1 kept leaving the road on fast
      # targets (docs/experiments.md, 2026-12-13). Up to 85, with tied pedals, 3 of 8 seeds
      # missed a goal against 1 of 10 here (2026-12-17, "Tied pedals").
      speed_range: [50, 70]
      speed_change_prob: 0.005     # a new target speed every 4 s on average
      # Only steering is learned here, so only its terms pay; the gas/brake constants are the
      # next stage's, which relabels with them.
      reward_weights: {gas: 0, brake: 0, speed: 0, low_speed: 0}
      optimal_speed: 0.445
      stall_penalty: 0
      stall_timeout: 100           # the next stage's; the controller never stalls anyway
    # Judged at the last stage's speeds: its criteria and hand-over see the steering at 70-80
    # rad/s. Judged at its own 50-70, seed 6 moved on with steering that left CTE 0.5 near
    # 72 rad/s, and its last stage gained 0% (docs/experiments.md, 2026-12-17, "The masked
    # stage judged at the last stage's speeds").
    eval_task: {speed_range: [70, 80]}
    # What the next stage needs of its steering, at its speeds: on the road and on the line.
    # Not reward per step >= 9.8, which at 70-80 rad/s asks for smooth steering too: it was
    # the one criterion missed on 2 of the 3 seeds of five that ran to the budget (docs/
    # experiments.md, 2026-12-24, "The masked stage's criteria").
    max_steps: 60000
    min_steps: 6000
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_cte, op: "<=", value: 0.45}
    entry:
      replay: clear              # forced-speed transitions follow other dynamics
      # The entry weights compete for the hand-over. The actor trains from the first step:
      # frozen for 6,000 steps while the critics learned the new dynamics, it made no
      # measurable difference (docs/experiments.md, 2026-12-24, "Which settings earn their place").
      evaluate: true
    hand_over: {weights: best}
    # 25-step critic targets (0.5 s). With the agent's 10 the stage met its criteria on 7 of 10
    # seeds (60-64, 70-74), with 25 on 10 of 10 from the same fixed-speed checkpoints
    # (docs/experiments.md, 2026-12-24, "The curriculum or its budget?"); with one-step ones
    # the critics learned to steer away from the line ("Why the masked stage failed").
    learner: {n_step: 25}
  - name: full_acceleration
    kind: full_acceleration
    task:
      # Lap time: 10 x the world units advanced along the centre line, plus the steering
      # terms; the paper's acceleration terms are off (docs/architecture.md, "Learning where
      # to be fast"). centre_abs pays -10 |cte| / 7 a step: the paper's centre term (10 -
      # (cte / 7)^2) costs a car 3 units off the line 0.2 a step, too little against what speed
      # earns; without it seed 5 sped up 3 units off the line and seed 4 0.8 (docs/experiments.md,
      # 2026-12-17, "Keeping the line at speed"). 15, not 10, now that the commands reach the
      # car's top speed: with 10 one seed of five came within 0.3 of the road's edge on a
      # test track (docs/experiments.md, 2026-12-24, "The speed commands' ceiling").
      reward_weights: {centre: 1, centre_abs: 15, oscillation: 1, off_road: 1, progress: 10,
                       gas: 0, brake: 0, speed: 0, low_speed: 0}
      optimal_speed: 0.445         # the warm start's constant speed, 66 rad/s (see below)
      stall_penalty: 0
      stall_timeout: 100           # 2 s below the low-speed threshold ends the episode
    # 120,000 steps, the rates falling to a tenth over them (the agent's lr_final_fraction).
    # With 60,000 the late evaluations of seeds 70-71 lapped 17-18 s but off the line (avg CTE
    # 0.49-0.81), so slower weights were handed over; with 120,000 the median seed lapped test
    # set 19 in 16.54 s against 18.63, every seed inside the CTE limits (docs/experiments.md,
    # 2026-12-25, "Keeping the line at speed in the last stage").
    max_steps: 120000
    min_steps: 120000              # the whole budget: the stage is judged on its lap time
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: lap_completion_rate, op: ">=", value: 1.0}
      # The goal is 0.5 on tracks the choice never saw; the ten picks of 8ff2b83 moved by
      # -0.03 to +0.06 from the evaluation tracks to the test tracks.
      - {metric: avg_cte, op: "<=", value: 0.45}
      # 2 world units inside the road's edge (7 from the centre line): in a trial run seed 7's
      # pick without it came within 0.2 of the edge and left the road on a test track. It
      # changes no pick of the ten runs in docs/results.md.
      - {metric: max_cte, op: "<=", value: 5.0}
    # A price on the line that the evaluations set (a Lagrange multiplier): after each, the
    # critics' weight on centre_abs grows by 5 x (avg CTE / 0.40 - 1), within +0..45, so it
    # rises only while the car drives off the line, and falls back once it holds it. 0.40 is
    # 0.05 under the criterion, the most picks moved on unseen tracks. Without it seed 60's
    # car drove off the line at speed from 37,000 steps on, its hand-over took slow early
    # weights and it lapped 13-20% slower than the median seed; with it every goal held on
    # test sets 20, 21 and 23 (docs/experiments.md, 2026-12-25, "The last stage at 180,000
    # steps", its third variant).
    price: {metric: avg_cte, target: 0.40, step: 5, max_weight: 45}
    # Gas and brake are commands to a target wheel speed, which the speed controller follows:
    # each step it moves by 12 * (gas - brake) rad/s and relaxes by a tenth of its gap to
    # 66 rad/s. One command then counts for ~10 steps, not one (docs/experiments.md,
    # 2026-12-16, "Gas and brake as speed commands"), and full gas holds 66 + 12 / 0.1 = 186
    # rad/s, the car's top speed (100 units/s). With rate 3 (96 rad/s) the learned driver sat
    # at that ceiling on every straight: seeds 50-54 lapped test set 14 in 21.18 s at the
    # median, 17.56 s now (docs/experiments.md, 2026-12-24, "The speed commands' ceiling").
    speed_command: {rate: 12, leak: 0.1, speed_range: [40, 190]}
    entry:
      replay: relabel
      # They start as the command that keeps 66 rad/s (gas = brake = 0.5); any speed that
      # varies along the lap from here on is TD3's.
      warm_start: {target: speed_controller, gradient_steps: 2000, critic_steps: 5000}
      evaluate: true               # the entry lap time, and a candidate for the hand-over
      # The actor trains from the first step: frozen for 12,000 steps while the critics learned
      # the other commands from the correlated exploration below, it made no measurable
      # difference (docs/experiments.md, 2026-12-24, "The later stages' settings").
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
      # still scores above the best over all 20: on 10, seed 1's pick came within 3 of the edge
      # and left the road on 4 of 20 test tracks (docs/experiments.md, 2026-12-22).
      confirm_episodes: 10
    learner:
      reward_offset: 17            # centre (~10) + progress (~0.7 a step at 66 rad/s, x10);
                                   # centre_abs takes ~0.7 of it at speed
      # The commands explore in stretches of about a second (Ornstein-Uhlenbeck, std 0.15),
      # the steering step by step as before, both scaling the agent's exploration_noise.
      exploration_noise_scale: [1, 6, 6]
      exploration_noise_correlation: [0, 0.98, 0.98]
      # The critics' targets back to the agent's 10 steps (0.2 s), as every lap-time figure
      # was measured: with 1-step ones the laps on seeds 50-54 were 25.63 s against 22.04
      # with 25 steps, every seed slower and further off the line (docs/experiments.md,
      # 2026-12-24, "The later stages' settings").
      n_step: 10
      actor_preactivation: 0       # not probed here with this stage's commands
    # Plain TD3: TD3+BC on the steering (alpha 0.1), adopted when a car left the road at every
    # evaluation with 1-step targets, made no measurable difference with 25-step ones
    # (docs/experiments.md, 2026-12-24, "The later stages' settings").
