"""Timed robot trajectories (Sec. 4.1, 6.2): drape strokes, Ruckig legs, one schedule, the bundle.

Pure computation on the outputs of drape, grasp plan and placement; it moves no robot.
"""
