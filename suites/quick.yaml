# The CPU smoke run of the study: minutes on 2 cores, same structure as suites/paper.yaml.
#
# Deviations from the paper (suites/paper.yaml), so the table says what it measured:
# - 64 px frames instead of 128, and a narrow 3D-ResNet18 (width 16, 2.1M parameters, fmap (128, 1, 4, 4)).
# - learning rate 1e-3 instead of 2e-5, and a budget of env steps instead of 1800 episodes.
# - two seeds, the two cheapest heads; `random` only (e2e trains the encoder: too slow for a smoke run).
suite: quick
description: CPU smoke run - random 3D-ResNet18 (width 16, 64 px) x two small heads x 2 seeds on routes 31/35/46
routes:
  file: routes_training.xml
  ids: ["31", "35", "46"]
env:
  name: highway
  options:
    image_size: 64
episode:
  max_steps: 400
  reward: {lane_invasion: -2.0, collision: -30.0}
encoders:
  - {name: random, options: {width: 16}}
heads: [avg1d_s, pro1d_s]
algorithm:
  name: ppo
  options:
    learning_rate: 1.0e-3
seeds: [0, 1]
num_envs: 10
budget:
  env_steps: 12800
