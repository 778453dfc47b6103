"""The shared core: kite model and topology, forces, integrators, scene files (pure, batched, no I/O)."""
