"""tiny-encoder: an example offenc-bench encoder plugin (see docs/plugins/encoder.md)."""
