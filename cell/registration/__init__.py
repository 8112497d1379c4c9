"""Setup-phase registration: where the mold really stands, by depth camera and by touch.

Works on ``cell.hal`` interfaces and ``plans`` only; never imports the emulator or a driver.
"""
