"""Fixtures shared by several test modules."""

import pytest
import torch
from wire_helpers import Sockets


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
