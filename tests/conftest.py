"""Fixtures shared by several test modules."""

import signal

import pytest
import torch
from wire_helpers import Sockets

# Tests send SIGINT and SIGHUP to the processes they start and check what those do. A shell that runs the
# suite in the background (`make test &` in a script, `nohup make test`) starts it with SIGINT or SIGHUP
# ignored, and an ignored signal stays ignored in every child (Python then installs no Ctrl-C handler, and
# the services keep a SIGHUP that nohup asked them to ignore), so those tests would fail for the shell's
# sake: the session gives both their default handling back, for itself and every process it starts.
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.signal(signal.SIGHUP, signal.SIG_DFL)


@pytest.fixture
def one_torch_thread():
    """One torch thread for the test, restored after: on two shared cores a second thread slows the
    small convolutions down, and the learning tests are sized for one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def sockets():
    """A :class:`wire_helpers.Sockets` whose sockets and context are closed after the test."""
    own = Sockets()
    yield own
    own.close()
