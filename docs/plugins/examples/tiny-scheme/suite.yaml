# `tinyae` pretrained by the shared loop on a corpus that `run` renders first, beside `random`.
suite: tiny-scheme
routes: {file: routes_training.xml, ids: ["31"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 10}
corpus: {dir: videos, hours: 0.005, image_size: 32, video_seconds: 6}
encoders:
  - {name: random, options: {width: 8}}
  - name: tinyae
    options: {channels: 8}
    pretrain: {data: videos, steps: 20, batch_size: 8, num_workers: 0, noise: 0.1}
heads: [avg1d_s]
algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
