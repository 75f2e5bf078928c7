"""I/O adapters off the hot path: shared-memory rings, the I/O process, Zenoh streaming, MCAP logs."""
