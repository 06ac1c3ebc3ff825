"""Scoring: one run (``single_run``: encoder -> head -> envs -> algorithm -> evaluation -> probe -> result),
its identity (``identity``: run ids and folders) and the feature-tap check (``taps``), grouped with the
capabilities around it:

- ``execution``: the suite runner and its executors (local, Ray), resources per run;
- ``scoring``: the evaluation drives and their CARLA leaderboard 1.0 records;
- ``probe``: the linear probe, its reference rows, its curves over pretraining and the feature diagnostics;
- ``tools``: ``plan`` (with its calibration), ``verify`` and ``smoke``.
"""
