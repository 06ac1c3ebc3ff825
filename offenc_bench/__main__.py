"""`python -m offenc_bench` is the `offenc-bench` command."""

import sys

from offenc_bench.cli import main

sys.exit(main())
