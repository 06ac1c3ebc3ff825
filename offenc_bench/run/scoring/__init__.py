"""What a trained policy scores: ``evaluation`` (its drives of each route from the start) and
``carla_scores`` (CARLA leaderboard 1.0 route records and the global record of those drives)."""
