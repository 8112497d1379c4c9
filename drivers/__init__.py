"""Implementations of the HAL interfaces.

``drivers.pybullet`` (fakes on the emulator) and ``drivers.can`` (real devices over python-can).
"""
