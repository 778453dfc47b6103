"""Fixtures shared by every test folder; the helpers behind them live in tests/rig.py."""

import pytest

from tests import rig


@pytest.fixture
def router(tmp_path):
    """A real `kites router` on a free 127.0.0.1 port, state in tmp_path: a ``rig.Router`` (proc, endpoint)."""
    with rig.router_running(tmp_path) as running:
        yield running
