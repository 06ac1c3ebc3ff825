# The `reinforce` algorithm trains every run of this suite (the algorithm is one per suite).
suite: tiny-algorithm
routes: {file: routes_training.xml, ids: ["31"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 10}
encoders:
  - {name: random, options: {width: 8}}
heads: [avg1d_s]
algorithm: {name: reinforce, options: {steps_per_update: 8}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
