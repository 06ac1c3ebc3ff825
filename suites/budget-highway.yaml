# The budget evidence of suites/budget.yaml on the top-down `highway` env (the old CPU board's), to compare:
# the same settings, the corpus of suites/paper-cpu.yaml.
suite: budget-highway
description: Budget evidence - state control, random and MoCo on avg2d_s, highway 48 px, 1 seed, 150k env steps
routes:
  file: routes_training.xml
  ids: ["31", "35", "46"]
env:
  name: highway
  options:
    image_size: 48
    max_steer: 0.35
episode:
  max_steps: 400
  reward: {lane_invasion: -2.0, collision: -30.0}
corpus: {dir: data/corpus-paper-cpu, hours: 0.25, image_size: 48, video_seconds: 10}
encoders:
  - {name: random, options: {width: 8}}
  - {name: moco, options: {width: 8}, pretrain: {data: data/corpus-paper-cpu, steps: 400, batch_size: 16}}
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
  env_steps: 150000
