"""Built-in offenc-bench plugins."""
