"""Process plumbing shared by every process of the package (daemon, I/O child, demo, monitor, the
emulator's ``python -m firmware_sim``): the SIGINT/SIGTERM stop handling. Imports nothing of the package."""
