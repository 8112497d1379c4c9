"""HAL fakes on the PyBullet cell emulator: robot, gripper, heater and camera on one world.

Drivers translate HAL hooks into calls on ``sim.World``; checks stay in ``cell.hal``.
"""
