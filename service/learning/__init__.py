"""Lightning training core: arrays in, checkpoint and metrics out (no database)."""
