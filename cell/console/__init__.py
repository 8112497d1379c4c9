"""The operator console of a running cell: a control API, its web page and what feeds them.

The manager's thread publishes snapshots onto a board (``board.py``); the server's thread only
reads the board and queues commands through the run's operator input. Nothing here drives a
device or reads the emulator.
"""
