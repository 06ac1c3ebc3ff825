"""Stage 1, what to score: the suite YAML (schema, errors, expansion into runs), its corpus block, its routes."""
