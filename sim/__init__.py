"""The PyBullet cell emulator: world, ply in the world, depth rendering, fault injection.

Holds the one PyBullet client of an emulated cell; may import ``plans`` but never ``cell``
or ``drivers``.
"""
