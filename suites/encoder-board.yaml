# The CPU encoder board (leaderboard/encoders/): every encoder on the paper's best head family (avg2d_s),
# 5 seeds, the state control beside them. Its structure is suites/paper.yaml's; what it changes, so every
# table says what it measured:
# - env `bullet` (the paper's first-person view, our pybullet camera on the same routes) at 48 px instead of
#   128 px; steering lock 0.35 rad instead of 0.785, initial policy std 0.3 instead of 1.0 and PPO learning
#   rate 1e-3 instead of 2e-5 (set on the state control and `random` only, never on the ranked entries).
# - budget 100,000 env steps per run (157 PPO iterations of 10 envs x 64 steps) instead of 1800 episodes
#   (~700k steps), chosen from suites/budget.yaml's curves (leaderboard/README.md): the state control has
#   converged by ~40k steps and the pixel rows are still moving at 100k-150k; later than ~120k the state
#   control at lr 1e-3 drifts off again.
# - a narrow 3D-ResNet18 (width 8, fmap (64, 1, 3, 3)) for every encoder, e2e included.
# - pretraining on a 15-minute corpus of our first-person videos (48 px, 91 videos of 10 s, each in its own
#   look, none the RL env's) that `run` renders first, 1,500 steps of 16 samples per scheme and 3,000 for
#   BYOL (its loss still fell 7% over the last 150 of 1,500 steps; the loss curves and where they flatten
#   are in leaderboard/README.md) instead of days on BDD100K dashcam video.
#   The VAE keeps the plugin's beta 0.02 per value (the paper's weight 1 is 50x more KL).
# - the linear probe on 512 training clips and 128 held-out clips of other videos, in pixels of the 48 px view,
#   between its two reference rows (raw pixels, a width-8 backbone trained 600 steps on the targets). Its
#   mean R^2 counts lateral offset, heading error and road offset, not gap ahead (`probe.targets`): on this
#   corpus's held-out videos even the backbone trained on the targets predicts the gap worse than the
#   training mean (R^2 -0.43 [-1.31, -0.01]; raw pixels -0.08 [-0.47, 0.13]), while it reads the other three
#   (lateral 0.45 [0.26, 0.62], heading 0.46 [-0.19, 0.63], road 0.59 [0.17, 0.70]; raw pixels 0.30, 0.24,
#   0.50). 84% of the gap's variance lies between videos (the traffic of each), and the held-out videos'
#   mean gap differs from the training videos'. The gap is still fitted and shown, marked "not counted".
# - a control the paper does not have: `state`, PPO with the FC 200/50 actor and critic on the env's ground
#   truth (README: "The state control"); the board counts as valid only where it learns.
# - as in suites/paper.yaml (see its header): PPO with RLlib's semantics, clips one env step (0.1 s) apart
#   in pretraining, probe and RL, MoCo without same-video negatives, the final policy driving each whole
#   route once from its start for the CARLA route records.
# Seeds: 5, the issue's "3 seeds (5 if the CIs need it)": with 3 the VAE's AUC interval spans -0.01 to 0.53
#   (leaderboard/README.md), so 3 cannot place it; seeds 0-2 were run first and keep their run ids.
# Compute: about 11 CPU-hours on 2 cores, measured (pretraining ~1 h; 35 frozen and state runs 4.6 h, 5-17 min
# each beside other work; e2e runs ~60-70 min each on one thread: the RL loss trains the encoder too).
suite: encoder-board
description: CPU encoder board - 7 encoders (width 8) x avg2d_s x 5 seeds + state control, bullet 48 px, 100k env steps per run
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
controls:
  - {encoder: state, head: fc_s}
encoders:
  - {name: random, options: {width: 8}}
  - {name: moco, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 1500, batch_size: 16}}
  - {name: byol, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 3000, batch_size: 16}}
  - {name: dpc, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 1500, batch_size: 16}}
  - {name: vae, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 1500, batch_size: 16}}
  - {name: yolopv2, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 1500, batch_size: 16}}
  - {name: e2e, options: {width: 8}}
heads: [avg2d_s]
probe: {data: data/corpus-bullet-cpu, clips: 512, targets: [lateral_offset, heading_error, road_offset]}
algorithm:
  name: ppo
  options:
    learning_rate: 1.0e-3
    init_noise_std: 0.3
    tensorboard: false
seeds: [0, 1, 2, 3, 4]
num_envs: 10
budget:
  env_steps: 100000
