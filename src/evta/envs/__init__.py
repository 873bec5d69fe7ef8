"""Environments: MetaWorld (rendered offscreen), LIBERO (where installed) and a synthetic random walk."""

import os

# MuJoCo picks its GL backend at first import; offscreen EGL is the one that works headless. Set it here so
# any import of evta.envs.* happens before metaworld/mujoco choose GLFW.
os.environ.setdefault("MUJOCO_GL", "egl")
