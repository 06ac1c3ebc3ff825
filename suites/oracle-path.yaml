# A diagnostic of the encoder board (leaderboard/README.md, "The plugin oracle on the board does not drive"):
# suites/encoder-board.yaml's env, corpora, oracle control and PPO, with the avg2d heads at learning rate 1e-3
# (the state control's 3e-4 stays for fc heads), the state and oracle controls and the random floor, no probe
# (the numbers below are its oracle and random runs; its state control has the board's settings). On
# the board's rate 3e-4 the oracle did not drive (seed 0: -30.8 per episode, 0.68 collisions); at 1e-3 it
# does not either (-23.1, -35.9, -36.4; random -34.9). Run it with the board's checkpoints in place:
#   mkdir -p runs/leaderboard/checkpoints && cp leaderboard/checkpoints/oracle-725313a0b8ce.pt runs/leaderboard/checkpoints/
#   offenc-bench run suites/oracle-path.yaml --out runs/leaderboard --threads 1
# Compute (2 cores): corpora ~5 min if not rendered; 3 state runs of ~10 min, 6 pixel runs of ~14 min.
suite: oracle-path
description: oracle pixel-path check (avg2d_s learning rate) - state and oracle controls and the random floor, bullet 48 px, 100k env steps per run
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
heads: [avg2d_s]
algorithm:
  name: ppo
  head_options:
    - {heads: "avg2d_*", options: {learning_rate: 1.0e-3}}
  options:
    learning_rate: 3.0e-4
    init_noise_std: 0.3
    tensorboard: false
seeds: [0, 1, 2]
num_envs: 10
budget:
  env_steps: 100000
