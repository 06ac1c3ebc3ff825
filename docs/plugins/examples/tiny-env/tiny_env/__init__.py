"""tiny-env: an example offenc-bench env plugin (see docs/plugins/env.md)."""
