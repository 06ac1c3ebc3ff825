"""What the built-in route-driving envs share: the env base (``base``: the episode on a CARLA route),
option tables and episode checks (``common``), the road geometry (``road``), the top-down view and its
labels (``topdown``), and the corpus recorders' autopilot (``recording``)."""
