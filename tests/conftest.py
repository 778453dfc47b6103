"""Fixtures shared by every test folder; the helpers behind them live in tests/rig.py."""

import pytest

from tests import rig


@pytest.fixture
def router(tmp_path):
    """A real `kites router` on a free 127.0.0.1 port, state in tmp_path: a ``rig.Router`` (proc, endpoint)."""
    running = rig.start_router(tmp_path)
    try:
        yield running
    finally:
        rig.stop(running.proc)
