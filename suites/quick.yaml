# The CPU smoke run of the study: a few minutes on 2 cores, same structure as suites/paper.yaml.
#
# Deviations from the paper (suites/paper.yaml), so the table says what it measured:
# - 48 px frames instead of 128 and a narrow 3D-ResNet18 (width 8: 0.53M parameters, fmap (64, 1, 3, 3)),
#   the CPU boards' size. Until 2026-12-24 the quick suite ran at 64 px and width 16, which made its test
#   (the README's first command) about 1,000 CPU-seconds on one core, half of the test suite's whole
#   time budget, for pixel rows that are early in learning at either size.
# - steering lock 0.35 rad instead of the env's 0.785 default, and an initial policy std of 0.3 instead
#   of 1.0: with a 25k-step budget the agent must start from steering noise that does not put it into the
#   barrier within a second.
# - learning rate 1e-3 instead of 2e-5, and a budget of 25,600 env steps (40 PPO iterations of 10 x 64)
#   per run instead of 1800 episodes.
# - one seed and one small head (avg2d_s, which keeps the 4x4 spatial map); encoders `random` and `vae`
#   only (e2e trains the encoder by backprop: ~27 env steps/s on this CPU, too slow for a smoke run).
# - the `state` control beside them (fc_s on the env's ground truth, never ranked): with one seed the
#   report's validity verdict cannot pass (no interval), but the row shows what the budget allows.
# - pretraining: the VAE trains for 60 steps of 16 clips (960 clips) on a 7-minute
#   corpus that `run` renders first into suites/data/corpus-quick (87 videos of 5 s, 48 px, each with
#   its own look, none the RL env's); the paper trained for days on BDD100K. The linear probe (R^2 of
#   lateral offset, heading error, gap ahead and road offset in pixels, on the corpus' 21 held-out
#   videos) runs on both encoders beside the raw-pixel reference row only. The other suites also train
#   a backbone on the targets for 600 steps as a ceiling; at this size 150 steps read the heading error
#   at R^2 -11 and the road offset at -0.36, below the training mean and below random's features (0.70
#   on the road offset), so here that row would mislead, and it cost ~3 of the run's CPU minutes.
# - evaluation (the CARLA-style route records): one 400-step drive from the start of each route instead
#   of the whole 2.4-2.9 km route.
# - as in suites/paper.yaml: PPO with RLlib's semantics (the ppo plugin's defaults) and clips one env step
#   (0.1 s) apart; the VAE keeps the plugin's beta 0.02 per value instead of the paper's weight 1.
suite: quick
description: CPU smoke run - random and VAE-pretrained 3D-ResNet18 (width 8, 48 px) x avg2d_s on routes 31/35/46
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
corpus: {dir: data/corpus-quick, hours: 0.12, image_size: 48, video_seconds: 5}
encoders:
  - {name: random, options: {width: 8}}
  - {name: vae, options: {width: 8}, pretrain: {data: data/corpus-quick, steps: 60, batch_size: 16}}
heads: [avg2d_s]
controls:
  - {encoder: state, head: fc_s}
probe: {data: data/corpus-quick, clips: 256, supervised_steps: 0}
algorithm:
  name: ppo
  options:
    learning_rate: 1.0e-3
    init_noise_std: 0.3
seeds: [0]
num_envs: 10
budget:
  env_steps: 25600
evaluation: {max_steps: 400}
