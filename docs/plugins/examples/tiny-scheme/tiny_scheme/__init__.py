"""tiny-scheme: an example offenc-bench encoder with a pretraining scheme (see docs/plugins/pretraining-scheme.md)."""
