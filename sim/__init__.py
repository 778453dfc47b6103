"""kiteSim: the simulation worker (a process that owns kites, steps them in real time, publishes frames)."""
