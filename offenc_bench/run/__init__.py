"""Stage 2, scoring: the suite runner and its executors (local, Ray, shards), one run, run identity,
evaluation drives, CARLA scores, the feature-tap check, the linear probe, ``plan`` and ``verify``."""
