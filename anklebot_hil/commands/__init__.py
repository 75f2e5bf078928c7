"""Operator commands, transport aside: parsing (the verbs and their bounds), the inbox the loop polls,
the daemon's gate (identity, rate limit, deadlines, stop lane, audit) and the replies and schemas.

Layers: below ``loop`` (whose daemon polls the inbox) and ``io`` (whose I/O process runs the gate
and whose Zenoh adapter, io/streaming/command_server.py, carries queries to it and replies back).
"""
