# Budget evidence for the CPU boards (issue 11, item 3): the state control, `random` and one pretrained
# encoder (MoCo) on avg2d_s, one seed, with a long budget, to see where the state control converges and
# whether the pixel rows are still moving apart. leaderboard/README.md plots these curves and chooses the
# boards' budget from them. Settings are the CPU boards' (suites/encoder-board.yaml):
# - env `bullet` (the paper's first-person view) at 48 px, steering lock 0.35 rad, initial policy std 0.3,
#   PPO learning rate 1e-3 (tuned on the state control and random only, never on the entries);
# - a width-8 3D-ResNet18; MoCo pretrained 400 steps of 16 samples on a 15-minute corpus of bullet videos.
suite: budget
description: Budget evidence - state control, random and MoCo on avg2d_s, bullet 48 px, 1 seed, 150k env steps
routes:
  file: routes_training.xml
  ids: ["31", "35", "46"]
env:
  name: bullet
  options:
    image_size: 48
    max_steer: 0.35
episode:
  max_steps: 400
  reward: {lane_invasion: -2.0, collision: -30.0}
corpus: {dir: data/corpus-bullet-cpu, hours: 0.25, image_size: 48, video_seconds: 10, env: bullet}
encoders:
  - {name: random, options: {width: 8}}
  - {name: moco, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 400, batch_size: 16}}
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
