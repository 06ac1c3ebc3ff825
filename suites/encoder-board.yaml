# The CPU encoder board (leaderboard/encoders/): every encoder on the paper's best head family (avg2d_s),
# 3 seeds, the state and oracle controls beside them. Its structure is suites/paper.yaml's; what it changes, so
# every table says what it measured:
# - env `bullet` (the paper's first-person view, our pybullet camera on the same routes) at 48 px instead of
#   128 px; steering lock 0.35 rad instead of 0.785, initial policy std 0.3 instead of 1.0 and PPO learning
#   rate 3e-4 instead of 2e-5, chosen on the state control only, never on the ranked entries: over its last
#   100 episodes at 100k env steps, seeds 0-2 on the AMD EPYC machine of 2026-12-24, 1e-3 (the previous
#   board's) gave -11.8, -3.6, -6.3 (median -6.3, below the validity rule's -5; the previous board's 5 seeds
#   -3.2, -17.8, -2.9, -3.8, -27.4) and 3e-4 gave -2.0, -8.4, -3.2 (median -3.2).
# - budget 100,000 env steps per run (157 PPO iterations of 10 envs x 64 steps) instead of 1800 episodes
#   (~700k steps), chosen from suites/budget.yaml's curves (leaderboard/README.md).
# - a narrow 3D-ResNet18 (width 8, fmap (64, 1, 3, 3)) for every encoder, e2e included. 48 px and width 8 were
#   kept from the oracle control's evidence (leaderboard/README.md, *The oracle control*): a width-8 backbone
#   trained on the driving state and frozen under avg2d_s drives as well as the state control itself at 48 px
#   (seed 0, 100k env steps: -13.0 per episode, 0.33 collisions, against the state control's -11.8, 0.28), so
#   the pixel-to-action path is not what holds the pixel rows back; a wider or larger frame is not needed.
# - two corpora that `run` renders first (the paper used BDD100K dashcam video):
#   - transfer (pretraining, the transfer probe): 30 minutes of our first-person videos (48 px, 360 videos of
#     5 s) in 12 looks (appearance and camera mount, none the RL env's), each shared by ~30 videos, so videos
#     of one look are each other's negatives: with a look per video the previous board's MoCo and BYOL put
#     77-81% of their fmap variance between videos and learned the video, not the road;
#   - in-domain (the board's probe, the oracle): 15 minutes of the RL env itself (its options, look and
#     routes), 180 episodes of 5 s driven by the corpus autopilot.
# - pretraining budgets from evidence: each scheme keeps a snapshot every 500 steps and
#   `offenc-bench probe-curve` probes them on the in-domain corpus (curves in leaderboard/pretraining/); the
#   budgets below are the ones declared before the curves exist, and the README says where each flattened.
#   The VAE keeps the plugin's beta 0.02 per value (the paper's weight 1 is 50x more KL). BYOL's projector has
#   BatchNorm (standard BYOL; the previous board's had none and its top component held 75% of the variance).
# - the linear probe on 512 training clips and 128 held-out clips of held-out episodes of the in-domain corpus
#   (the leaderboard's probe column), and the same on the transfer corpus' held-out videos of its looks (the
#   probe table's transfer rows), each between its reference rows (raw pixels, a width-8 backbone trained 600
#   steps on the targets). The mean R^2 counts lateral offset, heading error and road offset, not gap ahead.
# - two controls the paper does not have, never ranked: `state`, PPO with the FC 200/50 actor and critic on
#   the env's ground truth; `oracle`, the width-8 backbone trained on that ground truth from in-domain clips,
#   frozen, under avg2d_s. The board counts as valid only where the state control learns.
# - as in suites/paper.yaml (see its header): PPO with one RLlib release's semantics (Ray 2.9), clips one env
#   step (0.1 s) apart in pretraining, probe and RL, MoCo without same-video negatives, the final policy
#   driving each whole route once from its start for the CARLA route records.
# Compute (declared, 2 cores): corpora ~5 min; pretraining ~2 h; 21 frozen and control runs of 5-17 min;
# 3 e2e runs of ~60-70 min: about 10 CPU-hours.
suite: encoder-board
description: CPU encoder board - 7 encoders (width 8) x avg2d_s x 3 seeds + state and oracle controls, bullet 48 px, 100k env steps per run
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
corpus:
  - {dir: data/corpus-bullet-looks, hours: 0.5, image_size: 48, video_seconds: 5, env: bullet, looks: 12}
  - {dir: data/corpus-bullet-rl, hours: 0.25, image_size: 48, video_seconds: 5, in_domain: true}
controls:
  - {encoder: state, head: fc_s}
  - {encoder: {name: oracle, options: {width: 8}, pretrain: {data: data/corpus-bullet-rl, steps: 3000, batch_size: 32, snapshot_every: 500}}, head: avg2d_s}
encoders:
  - {name: random, options: {width: 8}}
  - {name: moco, options: {width: 8}, pretrain: {data: data/corpus-bullet-looks, steps: 6000, batch_size: 16, snapshot_every: 500}}
  - {name: byol, options: {width: 8}, pretrain: {data: data/corpus-bullet-looks, steps: 6000, batch_size: 16, snapshot_every: 500}}
  - {name: dpc, options: {width: 8}, pretrain: {data: data/corpus-bullet-looks, steps: 3000, batch_size: 16, snapshot_every: 500}}
  - {name: vae, options: {width: 8}, pretrain: {data: data/corpus-bullet-looks, steps: 4000, batch_size: 16, snapshot_every: 500}}
  - {name: yolopv2, options: {width: 8}, pretrain: {data: data/corpus-bullet-looks, steps: 3000, batch_size: 16, snapshot_every: 500}}
  - {name: e2e, options: {width: 8}}
heads: [avg2d_s]
probe: {data: data/corpus-bullet-looks, in_domain: data/corpus-bullet-rl, clips: 512, targets: [lateral_offset, heading_error, road_offset]}
algorithm:
  name: ppo
  options:
    learning_rate: 3.0e-4
    init_noise_std: 0.3
    tensorboard: false
seeds: [0, 1, 2]
num_envs: 10
budget:
  env_steps: 100000
