"""Stage 3, what a run leaves: ``result.json`` and ``curves.csv``, the versioned schema, atomic writes."""
