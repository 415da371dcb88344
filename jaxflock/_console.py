"""The ``jaxflock`` console script and ``python -m jaxflock``.

Ctrl-C is recorded from this module's first line, which the package's
``__init__`` runs first when launched as the command line, before anything
else is imported: an interrupt inside an import would otherwise end in a
traceback (or be lost), and the command line promises one line and exit code
130 at any moment. Only the interpreter's own start-up, before the package
is imported, is left to Python's default. A SIGINT that the parent process set to be ignored
stays ignored.
"""

import signal

_pending: list = []
if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
    signal.signal(signal.SIGINT, lambda signum, frame: _pending.append(signum))


def entry() -> None:
    from .cli import entry as run  # the imports happen here, with Ctrl-C recorded

    run(interrupted=_pending)
