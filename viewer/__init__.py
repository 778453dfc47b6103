"""kiteDisplay: the viser browser scene standing in for the CAVE."""
