"""``python -m offenc_bench.cli``: the same command line as ``offenc-bench``."""

import sys

from offenc_bench.cli import main

sys.exit(main())
