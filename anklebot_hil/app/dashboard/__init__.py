"""``anklebot-hil dashboard``: a browser page (and optionally Foxglove) fed from the daemon's Zenoh streams.

Its own process, a Zenoh subscriber like any other: a slow browser can never reach the 2 kHz loop.
See docs/dashboard.md.
"""
