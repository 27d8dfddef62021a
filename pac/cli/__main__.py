"""``python -m pac.cli``: how the supervisor and the launcher start processes."""

import signal
import sys

from pac.cli.main import main

code = main()
# The command has returned: a SIGTERM or SIGINT now (a supervisor stopping a process that is
# already ending on its own, e.g. a worker at the end of the run) must not turn its exit
# status into death by signal while the interpreter shuts down, which restores the default
# handlers.
signal.signal(signal.SIGTERM, signal.SIG_IGN)
signal.signal(signal.SIGINT, signal.SIG_IGN)
sys.exit(code)
