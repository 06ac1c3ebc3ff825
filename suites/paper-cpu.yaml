# The paper's matrix at CPU size: every encoder, all six heads (less pro1d on dpc/yolopv2), 3 seeds, about
# two hours on 2 cores.
# This is the suite of the published leaderboard (leaderboard/): its structure is suites/paper.yaml's.
#
# Deviations from the paper (suites/paper.yaml), so every table says what it measured:
# - env `highway` (the fast top-down view) at 48 px instead of the first-person camera at 128 px; steering
#   lock 0.35 rad instead of 0.785 and an initial policy std of 0.3 instead of 1.0, as in the quick suite.
# - a narrow 3D-ResNet18 (width 8, fmap (64, 1, 3, 3)) for every encoder, e2e included.
# - PPO learning rate 1e-3 instead of 2e-5, and 9,600 env steps (15 PPO iterations of 10 envs x 64 steps)
#   per run instead of 1800 episodes: e2e trains at ~70 env steps/s here, frozen encoders at 200-500.
# - pretraining on a 15-minute corpus of our top-down videos (48 px, 90 videos of 10 s, each in its own
#   look, none the RL env's) that `run` renders first, 200 steps of 16 samples per scheme, instead of days
#   on BDD100K dashcam video.
# - the linear probe on 512 training clips (of 68 videos) and 128 held-out clips (of 22 other videos), in
#   pixels of the 48 px view; its reference rows are raw pixels and a width-8 backbone trained 600 steps
#   on the targets. At 48 px a lane is 3-4 px wide, so the lateral offset within it varies by under 1 px
#   (sd 0.6-0.8 px): the probe's lateral-offset column is near its resolution limit here (the CPU boards,
#   suites/encoder-board.yaml, use the first-person `bullet` view, where its sd is 12 px). The probe's mean
#   R^2 counts lateral offset, heading error and road offset, not gap ahead (`probe.targets`): in a check
#   run of one seed every one of its eight probes scored -0.44 on the gap on held-out videos (86% of its
#   variance lies between videos, and their mean differs from the training videos'), while road offset
#   was read up to 0.66.
# - the `state` control (fc_s and fc_xl on the env's ground truth), which the paper does not have.
# - evaluation as in the paper suite: the final policy drives each whole route once from its start.
# - as in suites/paper.yaml (see its header): PPO with RLlib's semantics (squared value error clamped at
#   10, an actor with mean and log-std outputs, critic output gain 1, our L1 1e-5 / L2 1e-4 on the head
#   weights), clips one env step (0.1 s) apart in pretraining, probe and RL, MoCo without same-video
#   negatives, and no pro1d rows for dpc and yolopv2 (no learned projection). The VAE keeps the plugin's
#   beta 0.02 per value (the paper's weight 1 is 50x more KL) so that 200 steps learn a reconstruction.
suite: paper-cpu
description: The paper's matrix at CPU size - 7 encoders (width 8) x 6 heads x 3 seeds, highway 48 px, 9,600 env steps per run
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
  - {name: e2e, options: {width: 8}}
  - {name: moco, options: {width: 8}, pretrain: {data: data/corpus-paper-cpu, steps: 200, batch_size: 16}}
  - {name: byol, options: {width: 8}, pretrain: {data: data/corpus-paper-cpu, steps: 200, batch_size: 16}}
  - {name: dpc, options: {width: 8}, pretrain: {data: data/corpus-paper-cpu, steps: 200, batch_size: 16}}
  - {name: vae, options: {width: 8}, pretrain: {data: data/corpus-paper-cpu, steps: 200, batch_size: 16}}
  - {name: yolopv2, options: {width: 8}, pretrain: {data: data/corpus-paper-cpu, steps: 200, batch_size: 16}}
heads: [pro1d_s, pro1d_xl, avg1d_s, avg1d_xl, avg2d_s, avg2d_xl]
# DPC and YOLOPv2 train no projection layer, so they have no proj tap for the pro1d heads.
exclude:
  - {encoder: dpc, head: "pro1d_*"}
  - {encoder: yolopv2, head: "pro1d_*"}
controls:
  - {encoder: state, head: fc_s}
  - {encoder: state, head: fc_xl}
probe: {data: data/corpus-paper-cpu, clips: 512, targets: [lateral_offset, heading_error, road_offset]}
algorithm:
  name: ppo
  options:
    learning_rate: 1.0e-3
    init_noise_std: 0.3
    tensorboard: false
seeds: [0, 1, 2]
num_envs: 10
budget:
  env_steps: 9600
