"""``drivers.can``: real heater and gripper over python-can, with a device simulator."""
