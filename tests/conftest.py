"""Suite-wide set-up.

A process started in the background by a non-interactive shell (``make test &``, a CI runner's
job) inherits SIGINT *ignored*, and so would every ``groundstation`` subprocess the tests start:
the tests that press Ctrl-C (SIGINT) on one would then find it ignored, as the CLI rightly keeps
an inherited SIG_IGN (docs/safety.md, Exit paths). Handling SIGINT here makes the children start
with the default disposition (a handled signal is reset at exec; an ignored one is not), as they
would from a terminal.
"""

from __future__ import annotations

import signal

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
