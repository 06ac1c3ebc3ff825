# The `tiny` encoder beside the built-in `random` floor, on one highway route at 32 px: seconds on a CPU.
suite: tiny-encoder
routes: {file: routes_training.xml, ids: ["31"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 10}
encoders:
  - {name: random, options: {width: 8}}
  - {name: tiny, options: {channels: 8}}
heads: [avg1d_s, pro1d_s]
algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
