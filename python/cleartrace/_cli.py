"""The `cleartrace` console script: the command line, compiled into the package."""

import signal
import sys

from . import _native


def main() -> int:
    # A long command runs in Rust without returning to the interpreter, so
    # Python's own Ctrl-C handler would never run: let the signal act as it
    # does for the standalone binary (the commands that record install their
    # own handler and finish the episodes in flight).
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    return _native.run_cli(["cleartrace", *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
