"""tiny-head: an example offenc-bench head plugin (see docs/plugins/head.md)."""
