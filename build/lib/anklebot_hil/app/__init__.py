"""Applications: the CLI and what it runs (demo, service, study, monitor, doctor)."""
