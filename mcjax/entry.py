"""The ``mcjax`` console script. An interrupt that arrives while mcjax is still importing
(before the command line's own handlers are in place) ends the process with exit code 130
or 143 and one line, not a traceback; nothing has been written by then."""

import os
import signal


def early_interrupt(signum, frame) -> None:  # noqa: ARG001
    os.write(2, b"mcjax: interrupted during start-up; nothing was written\n")
    os._exit(128 + signum)


def main():
    signal.signal(signal.SIGINT, early_interrupt)
    signal.signal(signal.SIGTERM, early_interrupt)
    from mcjax.cli import main as cli_main

    return cli_main()
