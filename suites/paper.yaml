# The study's full configuration (Mohammed, Argun, Bonnotte, Ascheid): for a GPU.
#
# Paper setup kept as is: CARLA leaderboard training routes 31, 35, 46; 128 px RGB, 4-frame clips;
# 400-step episodes ended early only by a collision; reward -2 per lane invasion, -30 per collision;
# PPO with 10 envs x 64 steps, minibatch 128, 3 epochs, clip 0.1, value clip 10, adaptive KL penalty
# 0.3 (target 0.03), lambda 0.95, gamma 0.9, no entropy bonus, Adam lr 2e-5 (the ppo plugin's defaults);
# 1800 training episodes; 3 seeds; all six heads.
#
# Deviations from the paper, written here so every table says what it measured:
# - env: `bullet`, our first-person pybullet camera (128 px) on the same routes, instead of CARLA itself
#   (the `carla` env plugin drives a real CARLA server: set `env.name: carla` and its host/port).
# - pretraining data: the paper used BDD100K dashcam video, which cannot be downloaded here. `run` first
#   renders our own first-person corpus (the `corpus:` block: 10 h of 128 px video from the `bullet`
#   simulator with a differently mounted camera and every video in its own randomised look, none the RL
#   env's) into data/corpus, relative to this file's folder, i.e. suites/data/corpus. To use BDD100K
#   instead, delete the `corpus:` block and point each `data:` at a copy (`videos/{train,val}/*.mov`);
#   the probe needs our labelled corpus either way.
# - representation quality: a linear probe (held-out R^2 of lateral offset, heading error and gap ahead,
#   on 2048 training clips and 512 clips of the corpus' held-out videos) on every run's encoder.
# - encoder preset `paper`: 3D-ResNet18 at full width with a stem max-pool and a 1x1x1 projection to 2048
#   channels, so the actor-critic input is (2048, 4, 4) as in the paper's table (DPC: (128, 1, 8, 8)).
suite: paper
description: The paper's study - routes 31/35/46, 128 px, all heads, 3 seeds, 1800 episodes (GPU-sized)
routes:
  file: routes_training.xml
  ids: ["31", "35", "46"]
env:
  name: bullet
  options:
    image_size: 128
episode:
  max_steps: 400
  reward: {lane_invasion: -2.0, collision: -30.0}
corpus: {dir: data/corpus, hours: 10, image_size: 128, env: bullet}
encoders:
  - {name: random, options: {preset: paper}}
  - {name: e2e, options: {preset: paper}}
  - {name: moco, options: {preset: paper}, pretrain: {data: data/corpus, steps: 100000, batch_size: 64, image_size: 128}}
  - {name: byol, options: {preset: paper}, pretrain: {data: data/corpus, steps: 100000, batch_size: 64, image_size: 128}}
  - {name: dpc, options: {preset: paper}, pretrain: {data: data/corpus, steps: 100000, batch_size: 16, image_size: 128}}
  - {name: vae, options: {preset: paper}, pretrain: {data: data/corpus, steps: 100000, batch_size: 64, image_size: 128}}
  - {name: yolopv2, options: {preset: paper}, pretrain: {data: data/corpus, steps: 100000, batch_size: 32, image_size: 128}}
heads: [pro1d_s, pro1d_xl, avg1d_s, avg1d_xl, avg2d_s, avg2d_xl]
# DPC and YOLOPv2 train no projection layer, so they have no proj tap for the pro1d heads.
exclude:
  - {encoder: dpc, head: "pro1d_*"}
  - {encoder: yolopv2, head: "pro1d_*"}
probe: {data: data/corpus, clips: 2048}
algorithm:
  name: ppo
seeds: [0, 1, 2]
num_envs: 10
budget:
  episodes: 1800
