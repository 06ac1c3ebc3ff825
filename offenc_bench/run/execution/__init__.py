"""How a suite's runs are executed: ``suite_runner`` (a whole suite, the local executor, the report at the
end), ``ray_executor`` (every pretraining and run a Ray task) and ``resources`` (what one run asks for)."""
