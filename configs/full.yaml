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
      # fast targets through the whole budget (docs/results.md).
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
    # line (docs/results.md, "Why the masked stage failed on some seeds").
    n_step: 25
    hand_over: best
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: avg_reward_per_step, op: ">=", value: 9.8}
      - {metric: avg_cte, op: "<=", value: 0.45}   # the steering the next stage inherits
  - name: full_acceleration
    kind: full_acceleration
    tau: 0.005                     # the new speed terms must reach the critic's targets fast
    task:
      # About 66 rad/s (35 world units/s): CarRacing's longest tracks (~370 tiles) take
      # 2000 steps at 33, and a lap not completed within the 2000-step limit does not count.
      optimal_speed: 0.445
      stall_penalty: 0             # the car starts at rest: no -1000 per step while it speeds up
      stall_timeout: 100           # ... but 2 s below the low-speed threshold ends the episode
      reward_weights: {centre: 1, oscillation: 1, off_road: 1, gas: 0, brake: 0, speed: 1,
                       low_speed: 1}
    replay: relabel
    reward_offset: 20              # centre (~10) + speed (~10) a step
    # The actor's gas and brake start as the speed controller holding the speed above: the
    # masked stage's stored actions tracked targets the actor cannot see, and fitted to them
    # the car drove faster than their mean and left the road on some seeds.
    warm_start: {target: speed_controller, gradient_steps: 2000, critic_steps: 5000}
    evaluate_on_entry: true
    # TD3+BC: hold close to the data the critics know. Their gas/brake gradients point
    # every way (docs/results.md), and with 0.3 the car slowed below lap pace on 4 of 4
    # seeds that trained here; with 0.1, 2 of the 4 passed.
    bc_alpha: 0.1
    # ... and hold gas and brake near the controller the warm start fitted, not near the
    # masked stage's stored actions: held near those, the car slowed to 27 world units/s.
    bc_reference: speed_controller
    n_step: 1                      # one-step targets here: 25 left the road more in probes
    max_steps: 30000
    # The last stage hands to no other: the first evaluation meeting its criteria (the
    # warm start's, on entry, included) ends the run, and the final policy is judged on
    # fresh tracks anyway. TD3 fine-tuning here swings speed and CTE from one evaluation to
    # the next, so waiting for a second pass mostly waits for luck.
    min_steps: 0
    hand_over: best                # the evaluation meeting most criteria (then reward per step)
    criteria:
      - {metric: off_road_episodes, op: "==", value: 0}
      - {metric: lap_completion_rate, op: ">=", value: 1.0}
      - {metric: avg_cte, op: "<=", value: 0.5}
    patience: 1
