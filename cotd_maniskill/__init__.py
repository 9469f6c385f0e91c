"""cotd_maniskill: the VIMA-style tabletop world for ManiSkill3, and its demonstration data.

Importing the package loads nothing: the demonstration format (`demo_format`), the keyframe
dataset (`dataset`) and the changed-pixel rule (`residual`) work without SAPIEN or ManiSkill.
Importing `cotd_maniskill.tabletop_env` loads the simulator and registers the world
`CotdTabletop-v1`; `import tasks` registers the task packs on it.
"""
