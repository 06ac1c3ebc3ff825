"""What every command of the command line shares: the console its messages go to and the exit codes."""

from __future__ import annotations

from offenc_bench.console import log_console

#: A bad input (suite, flag, file): one message naming the file, the field and the fix.
EXIT_USAGE = 2
#: Work that started and could not finish (runs that failed, a full disk): the message says what to do.
EXIT_FAILED = 1
#: 128 + SIGINT, what a shell reports for Ctrl-C.
EXIT_INTERRUPTED = 130
#: Errors stay one line, progress lines whole in a log: greppable, copyable.
console = log_console()
