"""Pose refinement after any backend: ICP variants over Open3D (point-to-point, point-to-plane,
coloured ICP, generalized ICP), multi-scale, with robust kernels, scales from the reference."""
from regtool.refine.icp import REFINE_METHODS, RefineOptions, prepare_refinement, refine_pose, refine_poses

__all__ = ["REFINE_METHODS", "RefineOptions", "prepare_refinement", "refine_pose", "refine_poses"]
