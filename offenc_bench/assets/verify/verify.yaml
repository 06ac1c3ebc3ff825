# `offenc-bench verify`'s fixed suite: is this install the one that made the published numbers?
#
# The quick suite's env, routes, episode rules, random encoder, head and PPO settings (suites/quick.yaml),
# with the state control beside it, one seed and a budget of 6,400 env steps (10 PPO iterations), so it
# runs in about a minute on 2 cores. No corpus and no pretraining: rendering and pretraining are what the
# quick suite adds, and they are the slow part. The reference numbers (reference.json beside this file) are
# this suite's results made by the code at the commit they name; `verify` compares a fresh run with them
# within the tolerances written there.
suite: verify
description: install check - random avg2d_s and the state control, highway 64 px, 1 seed, 6,400 env steps
routes:
  file: routes_training.xml
  ids: ["31", "35", "46"]
env:
  name: highway
  options:
    image_size: 64
    max_steer: 0.35
episode:
  max_steps: 400
  reward: {lane_invasion: -2.0, collision: -30.0}
encoders:
  - {name: random, options: {width: 16}}
heads: [avg2d_s]
controls:
  - {encoder: state, head: fc_s}
algorithm:
  name: ppo
  options:
    learning_rate: 1.0e-3
    init_noise_std: 0.3
    tensorboard: false
seeds: [0]
num_envs: 10
budget:
  env_steps: 6400
evaluation: {max_steps: 400}
