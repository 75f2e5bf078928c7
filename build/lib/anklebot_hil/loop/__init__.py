"""The fixed-rate loop: the daemon's cycle, its command inbox, clocks and real-time setup."""
