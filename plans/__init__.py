"""Offline planning for the layup cell: molds, jobs, drape, grasp, kinematics, placement.

Pure computation on numpy/scipy (and pinocchio, toppra, ruckig); never imports ``sim``,
``drivers`` or ``cell``, so it can be used from a notebook.
"""
