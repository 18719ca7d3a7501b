"""cpq_acme.utils.interrupts: SIGINT and SIGTERM stop a launcher as Ctrl-C does."""

import os
import signal
import time

import pytest

from cpq_acme.utils import interrupts


@pytest.fixture
def restored_handlers():
  saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
  yield
  for s, handler in saved.items():
    signal.signal(s, handler)


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_each_signal_raises_keyboard_interrupt_even_when_sigint_was_ignored(
    signum, restored_handlers):
  signal.signal(signal.SIGINT, signal.SIG_IGN)  # As `cmd &` in a script starts a program.
  interrupts.stop_on_signals()
  with pytest.raises(KeyboardInterrupt):
    os.kill(os.getpid(), signum)
    time.sleep(1.0)  # The handler runs at the next bytecode, long before this ends.
