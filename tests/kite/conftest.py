"""Fixtures of the kite tests."""

import numba
import pytest


@pytest.fixture(scope="module")
def one_numba_thread():
    """Step on one thread: the kernels run in parallel over kites, and these tests step one kite
    in many short calls. On a shared 2-core machine a parallel call cost up to 14 ms (the second
    thread has to be scheduled) against 13 us on one thread; a kite's arithmetic is the same."""
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)
