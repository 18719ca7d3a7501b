"""Stopping a long run cleanly: Ctrl-C, `kill -INT` and `kill -TERM` all end it the same way.

A launcher calls `stop_on_signals()` first thing in its `main`. Then each of those signals
raises `KeyboardInterrupt` in the main thread, which the launcher turns into its one-line
"interrupted: run the same command again to resume" exit, after its cleanup: the workdir
lock is given back, evaluator processes and Ray are shut down, and logs are flushed.
Checkpoints are written to a temporary file and renamed, so an interrupted save leaves the
previous one.

Without it:
- A program started in the background by a shell without job control (`nohup cmd &` in a
  script, as the long runs of this suite are started) inherits SIGINT as ignored. Python
  then installs no handler, and `kill -INT` does nothing at all.
- SIGTERM's default ends the process at once, skipping that cleanup.
"""

import signal


def _interrupt(signum, frame):
  del frame
  raise KeyboardInterrupt(signal.Signals(signum).name)


def stop_on_signals() -> None:
  """Makes SIGINT and SIGTERM raise KeyboardInterrupt in this process's main thread."""
  signal.signal(signal.SIGINT, signal.default_int_handler)
  signal.signal(signal.SIGTERM, _interrupt)
