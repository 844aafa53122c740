# Table 2's task (per-episode speed drawn uniformly from [10, 80] rad/s, speed observed) with
# this project's learner changes (docs/architecture.md, "The learner's changes from the
# paper"). `curriculum run configs/sampled_speed.yaml`
name: sampled_speed
seed: 0
agent:
  reward_offset: 10
  mirror_symmetry: actor        # see configs/fixed_speed.yaml
  reward_shaping: {centre_abs: 1}
  n_step: 10                    # as configs/fixed_speed.yaml; gamma stays 0.99: at 10 rad/s a
                                # correction takes longer than 0.97's horizon of ~33 steps
  lr_final_fraction: 0.1        # as configs/fixed_speed.yaml
  # Seed 7 saturated its steering tanh within 3,000 steps and steered one way for 9,000 more
  # (docs/experiments.md, 2026-12-17, "Sampled speeds: a saturated actor, and n-step targets").
  actor_preactivation: 0.01
eval:
  every_steps: 3000
  episodes: 10
stages:
  - name: sampled_speed
    kind: sampled_speed
    task: {speed_range: [10, 80], speed_distribution: uniform}
    max_steps: 60000
    hand_over: {weights: best}              # see configs/fixed_speed.yaml
