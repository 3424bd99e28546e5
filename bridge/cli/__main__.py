"""``python -m bridge.cli``: the ``hilbridge`` command."""

import atexit
import os
import sys
import threading

from bridge.cli.main import main

code = main()
if sys.argv[1:2] == ["node"] and all(t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
    # A node process (what `hilbridge run` starts per device) has written its logs and statistics
    # and closed its buses when main returns. The interpreter's own teardown after that (numba's
    # and LLVM's objects) takes ~0.5 s of wall and CPU time per process here, ~10x that in the CI
    # VM, and every run waits for its slowest node to exit: run the exit handlers, then leave.
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
sys.exit(code)
