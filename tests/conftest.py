"""Fixtures shared by every test folder; the helpers behind them live in tests/fabric.py."""

import pytest

from tests import fabric


@pytest.fixture
def router(tmp_path):
    """A real `kites router` on a free 127.0.0.1 port, state in tmp_path: a ``fabric.Router`` (proc, endpoint)."""
    running = fabric.start_router(tmp_path)
    try:
        yield running
    finally:
        fabric.stop(running.proc)
