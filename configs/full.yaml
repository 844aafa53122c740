# The paper's Limitations-section plan as a four-stage curriculum:
# fixed-speed steering -> sampled speeds -> steering under real gas/brake physics with gas and
# brake masked (a speed-tracking controller drives them along a changing target speed) ->
# gas and brake unmasked, the actor's gas/brake outputs warm-started from what the controller
# did. One layout for all stages, so every weight carries over.
# `curriculum run configs/full.yaml`; measured in docs/results.md.
name: full
seed: 0
layout:
  observe_speed: true
  speed_obs_range: [0, 150]     # wheel speed, rad/s; the same scale in every stage
  # The track's heading change this far ahead (world units), for every stage: the last one
  # must see a bend before it has to brake for it. Braking at 0.8 takes the car from 110 to
  # 50 rad/s in 7 units and 0.2 s (`python benchmarks/braking_distance.py`); 40 units is
  # 0.8 s ahead at 100 rad/s, time to brake and to turn in.
  lookahead: [5, 10, 20, 40]
agent:
  reward_offset: 10             # the steering reward is ~10 a step (see configs/fixed_speed.yaml)
  mirror_symmetry: actor        # no steering bias on the centre line (configs/fixed_speed.yaml)
  reward_shaping: {centre_abs: 1}  # the critics also see -|cte_n| (configs/fixed_speed.yaml)
  exploration_noise: 0.05       # held: the paper's 0.01 -> 0.005 explores too little to steer well
  noise_reduction: null
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: fixed_speed
    kind: fixed_speed
    task: {speed: 50}
    max_steps: 40000
    min_steps: 6000
    hand_over: best
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_reward_per_step, op: ">=", value: 9.8}
  - name: sampled_speed
    kind: sampled_speed
    task: {speed_range: [30, 75]}  # covers the masked stage's speeds
    max_steps: 30000
    min_steps: 6000
    hand_over: best
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_reward_per_step, op: ">=", value: 9.8}
  - name: masked_acceleration
    kind: masked_acceleration
    task:
      # Around the last stage's 66 rad/s. Up to 75, seed 1's steering left the road on
      # fast targets through the whole budget (docs/experiments.md, 2026-12-13).
      speed_range: [50, 70]
      speed_change_prob: 0.005     # a new target speed every 4 s on average
      # The agent only steers here: reward the steering terms only. The gas/brake constants
      # are the next stage's, so that stage's relabel recomputes its terms consistently.
      reward_weights: {gas: 0, brake: 0, speed: 0, low_speed: 0}
      optimal_speed: 0.445
      stall_penalty: 0
      stall_timeout: 100           # the next stage's; the controller never stalls anyway
    # Constant-wheel-speed transitions follow other dynamics, and the next stage's warm
    # start should imitate this stage's controller only.
    replay: clear
    max_steps: 50000
    min_steps: 6000
    # The critics first learn the new dynamics alone: trained at once, the carried-over
    # steering left the road within the first evaluations even where it entered meeting the
    # criteria. The entry evaluation lets those weights compete for the hand-over.
    hold_actor_steps: 6000
    evaluate_on_entry: true
    # Critic targets sum 25 steps (0.5 s) before bootstrapping. A steering change pays off
    # only once the heading has moved the car; with one-step targets the critics learned the
    # opposite sign from the held actor's data, and the released actor followed them off the
    # line (docs/experiments.md, "Why the masked stage failed").
    n_step: 25
    hand_over: best
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_reward_per_step, op: ">=", value: 9.8}
      - {metric: avg_cte, op: "<=", value: 0.45}   # the steering the next stage inherits
  - name: full_acceleration
    kind: full_acceleration
    tau: 0.005                     # the new terms must reach the critics' targets fast
    task:
      # The lap-time objective: world units advanced along the centre line, with the
      # steering terms. Every step the car stays on the road pays the same centre term
      # whatever its speed, so the reward of a step grows with the distance it covers: a
      # faster lap earns more. The paper's acceleration terms are off.
      reward_weights: {centre: 1, oscillation: 1, off_road: 1, progress: 10, gas: 0, brake: 0,
                       speed: 0, low_speed: 0}
      optimal_speed: 0.445         # the warm start's constant speed, 66 rad/s (see below)
      stall_penalty: 0
      stall_timeout: 100           # 2 s below the low-speed threshold ends the episode
    replay: relabel
    reward_offset: 17              # centre (~10) + progress (~0.7 a step at 66 rad/s, x10)
    # The actor's gas and brake start as the speed controller holding 66 rad/s, a constant
    # speed every track's lap fits in; any speed that varies along the lap from here on is
    # TD3's, from the progress it earns.
    warm_start: {target: speed_controller, gradient_steps: 2000, critic_steps: 5000}
    evaluate_on_entry: true        # the entry lap time, and a candidate for the hand-over
    # TD3+BC held near that constant-speed controller: plain TD3 left the road on all 10
    # tracks within its first iteration, the critics knowing gas and brake only from the
    # masked stage's narrow data; bc_alpha 2.5 within two evaluations. 0.1 and 0.5 stayed on
    # the road at every evaluation (docs/results.md, "The lap-time stage").
    bc_alpha: 0.1
    bc_reference: speed_controller
    n_step: 1
    max_steps: 30000
    min_steps: 30000               # the whole budget: the stage is judged on its lap time
    hand_over: best                # most criteria held, then fewest off road, then reward
                                   # per step, which grows with speed under this reward
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: lap_completion_rate, op: ">=", value: 1.0}
      - {metric: avg_cte, op: "<=", value: 0.5}
