# The `max1d_s` head beside the built-in `avg1d_s` on the same encoder.
suite: tiny-head
routes: {file: routes_training.xml, ids: ["31"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 10}
encoders:
  - {name: random, options: {width: 8}}
heads: [avg1d_s, max1d_s]
algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
