"""kiteServer: the Zenoh router the pieces meet at, and the storage holding the wind."""
