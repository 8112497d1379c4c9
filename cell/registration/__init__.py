"""Setup-phase registration: where the mold really stands, by depth camera and by touch.

``camera`` finds the mold in a depth cloud (against ``reference``'s CAD cloud), ``touch``
makes it exact with the draping robot's roller, ``register`` runs the two in order. Works on
``cell.hal`` interfaces and ``plans`` only; never imports the emulator or a driver
(``docs/registration.md``).
"""
