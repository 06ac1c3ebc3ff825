# The study's full configuration (Mohammed, Argun, Bonnotte, Ascheid): for a GPU.
#
# Kept as in the paper: CARLA leaderboard training routes 31, 35, 46; 128 px RGB, 4-frame clips;
# 400-step episodes ended early only by a collision; reward -2 per lane invasion, -30 per collision;
# steering only; PPO batch 640, minibatch 128, 3 epochs, clip 0.1, adaptive KL penalty 0.3 (target
# 0.03, x1.5 / x0.5), lambda 0.95, gamma 0.9, no entropy bonus, Adam lr 2e-5, He-normal init;
# 1800 training episodes; 3 seeds; all six heads. These are the ppo plugin's defaults, and PPO follows
# RLlib, which the paper used, in one release for every term: **Ray 2.9.0, its default (old) API stack**
# (the paper names no release; 2.9 is of its time and its PPO is the one most users of that time ran):
# - value loss clamp((V - R)^2, 0, 10): RLlib's vf_clip_param clamps the squared error (so a sample with
#   |V - R| > 3.16 gives the critic no gradient), not PPO2's clip of the change in V (Ray 1.10's rule:
#   `value_clip_mode: ppo2`);
# - the adaptive KL rule (x1.5 above twice the target, x0.5 below half of it, once per iteration) sees the
#   mean KL over every SGD step of every epoch, as Ray 2.9's LearnerInfoBuilder averages them
#   (`kl_statistic: all_steps`; Ray 2.40's new API stack adapts on the last minibatch's: `last_minibatch`);
# - an actor with two linear outputs, mean and log-std of the steering (RLlib's DiagGaussian,
#   free_log_std false), initial std 1 through the log-std bias; output-layer init gain 0.01 for the
#   actor, 1 for the critic (RLlib's fcnet).
#
# Every departure from the paper, so every table says what it measured:
# - env: `bullet`, our first-person pybullet camera (128 px) on the same routes, instead of CARLA itself
#   (the `carla` env plugin drives a real CARLA server: set `env.name: carla` and its host/port).
# - parallelism: 10 envs x 64 steps = the paper's batch of 640; the paper ran four agents (RLlib
#   workers). The same batch, a different split of it over envs.
# - horizon: the paper's table lists a horizon of 64. In RLlib `horizon` cuts episodes after that many
#   steps, which contradicts its own 400-step episodes; we read 64 as the rollout length per env and do
#   not cut episodes at 64 steps.
# - L1 and L2 regularisation: the paper names both but gives no coefficients. Ours: l1_coef 1e-5 and
#   l2_coef 1e-4 on sum|w| and sum w^2 over the actor's and critic's head weight matrices (not biases,
#   not the e2e encoder); 0 switches either off.
# - pretraining data: the paper used BDD100K dashcam video, which cannot be downloaded here. `run` first
#   renders our own first-person corpus (the `corpus:` block: 10 h of 128 px video from the `bullet`
#   simulator with a differently mounted camera and every video in its own randomised look, none the RL
#   env's) into data/corpus, relative to this file's folder, i.e. suites/data/corpus. To use BDD100K
#   instead, delete the `corpus:` block and point each `data:` at a copy (`videos/{train,val}/*.mov`);
#   the probe needs our labelled corpus either way.
# - time scale: pretraining and probe clips take frames one env step apart (0.1 s: the corpus is
#   rendered at 10 fps; BDD100K's 30 fps video would be read every third frame), the interval of the RL
#   frame stack. The paper does not say what interval its clips had.
# - schemes: MoCo and BYOL with temporal persistency (two clips of one video are positives; MoCo never
#   uses clips of the query's own video as negatives), InfoNCE temperature 0.1, EMA 0.99, on the same
#   3D-ResNet18 as every other encoder. The VAE uses the paper's Eq. 4: squared error summed over a
#   clip's values + KL summed over the latent, weight 1, batch mean (`beta: 1.0, reduction: clip`; the
#   plugin's default, used by the CPU suites, is beta 0.02 per value, 50x less KL). YOLOPv2 is YOLOPv2-style, not YOLOPv2: the same 3D-ResNet18 backbone (not
#   E-ELAN), a CenterNet-style box head (not anchors), drivable-area and lane-line heads, trained on the
#   labels our simulator renders (not BDD100K's).
# - encoder preset `paper`: 3D-ResNet18 at full width with a stem max-pool and a 1x1x1 projection to 2048
#   channels, so the actor-critic input is (2048, 4, 4) as in the paper's table (DPC: (128, 1, 8, 8)),
#   and a 2048-d projection `proj` for the pro1d heads ("the 2048 features from the projection layer").
#   DPC and YOLOPv2 train no projection layer, so they have no `proj` and no pro1d rows (`exclude`).
# - representation quality: a linear probe (held-out R^2 of lateral offset, heading error and gap ahead,
#   on 2048 training clips and 512 clips of the corpus' held-out videos) on every run's encoder, between
#   two reference rows (raw pixels, and a plain 3D-ResNet18 of the encoders' width, without the preset's
#   max-pool and 2048-channel projection, trained on the targets themselves).
# - aggregation: each run's reward is smoothed (mean over the last 100 episodes), then the median is
#   taken over seeds. The paper plots medians over seeds of smoothed curves without saying which comes
#   first; taking the median per episode and then smoothing gives slightly different numbers.
# - a control the paper does not have: `state` (`controls:`), PPO with the FC layers of each head size
#   (fc_s, fc_xl) on the env's ground truth instead of pixels, never ranked; the report says whether it
#   learns at the budget (the board's validity verdict).
# - the global record: CARLA leaderboard 1.0's (statistics_manager.compute_global_statistics), with
#   scores_std_dev; our episodes end at a collision, where CARLA drives on.
# Compute (not the paper's; `offenc-bench plan suites/paper.yaml` predicts it): each run takes 1 CPU core
# and an eighth of a GPU (8 runs share one GPU), each pretraining a whole GPU and 8 cores (its loader
# decodes video); the target is 4 hours on one 8-GPU node with ~100 cores.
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
  - {name: vae, options: {preset: paper}, pretrain: {data: data/corpus, steps: 100000, batch_size: 64, image_size: 128, beta: 1.0, reduction: clip}}
  - {name: yolopv2, options: {preset: paper}, pretrain: {data: data/corpus, steps: 100000, batch_size: 32, image_size: 128}}
heads: [pro1d_s, pro1d_xl, avg1d_s, avg1d_xl, avg2d_s, avg2d_xl]
controls:
  - {encoder: state, head: fc_s}
  - {encoder: state, head: fc_xl}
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
resources: {cpus: 1, gpus: 0.125, pretrain_cpus: 8, pretrain_gpus: 1}
compute_budget:  # the two machines it is meant for: one 8-GPU node, and one GPU with 16 cores
  - {hours: 4, gpus: 8, cpus: 96, nodes: 1}
  - {hours: 24, gpus: 1, cpus: 16, nodes: 1}
