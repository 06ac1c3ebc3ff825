# The CPU head board (leaderboard/heads/): the paper's heatmap, the six heads on three encoders (random, the
# floor; MoCo and BYOL, the paper's best schemes), 3 seeds, the state control with the FC layers of both head
# sizes beside them. Everything else is suites/encoder-board.yaml's (same env, budget, corpus, pretraining,
# probe and PPO settings, but the _xl heads' learning rate, below; the same --out shares its corpus and
# checkpoints), whose header lists every departure from the paper.
# Compute: about 7.5 CPU-hours on 2 cores, measured (54 frozen runs of ~7.5 min and 6 state runs of ~6 min, one
# a core; the pretraining is the encoder board's). As published it took 10.7 run-hours on three machines, 7 to
# 18 min a run (leaderboard/README.md, Head board).
suite: head-board
description: CPU head board - random, moco, byol (width 8) x 6 heads x 3 seeds + state controls, bullet 48 px, 100k env steps per run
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
  - {encoder: state, head: fc_xl}
encoders:
  - {name: random, options: {width: 8}}
  - {name: moco, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 1500, batch_size: 16}}
  - {name: byol, options: {width: 8}, pretrain: {data: data/corpus-bullet-cpu, steps: 3000, batch_size: 16}}
heads: [pro1d_s, pro1d_xl, avg1d_s, avg1d_xl, avg2d_s, avg2d_xl]
probe: {data: data/corpus-bullet-cpu, clips: 512, targets: [lateral_offset, heading_error, road_offset]}
algorithm:
  name: ppo
  options:
    learning_rate: 1.0e-3
    init_noise_std: 0.3
    tensorboard: false
  # The _xl heads learn at 1e-4, not the encoder board's 1e-3. Tuned on the state control fc_xl only (the
  # FC layers of every _xl head), never on the rows ranked here; mean reward over the last 100 training
  # episodes, seeds 0 and 1, this suite's settings: 1e-3: -11.46, -9.84 (and -10.80 at seed 2); 3e-4: -9.76,
  # -7.66 (both reach ~-4 by 40k env steps, then drift back); 1e-4: -2.68, -1.50, against the validity
  # rule's -5. fc_s meets the rule at 1e-3 (the encoder board), so the _s heads keep it. A departure from
  # the paper, which uses one learning rate (2e-5) for every head.
  head_options:
    - {heads: "*_xl", options: {learning_rate: 1.0e-4}}
seeds: [0, 1, 2]
num_envs: 10
budget:
  env_steps: 100000
