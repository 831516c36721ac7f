"""SafePicking (Wada, James, Davison, ICRA 2022): safe extraction of a grasped object from a pile.

Modules:
  heightmap -- the top-down max-height grid and target mask, from points (camera) or from convex hulls (rays)
"""
