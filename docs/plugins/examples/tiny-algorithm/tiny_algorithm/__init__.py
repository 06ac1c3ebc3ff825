"""tiny-algorithm: an example offenc-bench algorithm plugin (see docs/plugins/algorithm.md)."""
