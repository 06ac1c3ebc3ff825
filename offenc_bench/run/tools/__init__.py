"""Tools around a suite: ``plan`` (its runs, resources and predicted wall time; ``calibration`` holds the
measured rates it can read), ``verify`` (this install against shipped reference numbers) and ``smoke``
(every stage once, tiny, on a new machine)."""
