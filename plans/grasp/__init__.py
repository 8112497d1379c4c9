"""Grasp planning (paper Sec. 6): where the grasping robots hold the ply at every stage."""
