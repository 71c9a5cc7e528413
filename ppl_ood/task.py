"""The constants of the task (paper V, made concrete), shared by every layer.

The simulator, the data contract, the models and the evaluation all read these, so this ground
module imports nothing. Changing one changes the meaning of every dataset and checkpoint.
"""

SPEED = 2.0
"""Forward speed of the rear-axle midpoint (m/s)."""
DT = 0.25
"""Control step (s)."""
HORIZON = 16
"""Steps per motion (4 s)."""
MAX_STEER_DEG = 30.0
"""Steering limit (degrees); action 1.0 is this angle (positive = left turn)."""
IMAGE_SHAPE = (36, 64, 3)
"""Camera image (height, width, channel), uint8 RGB, as stored."""
IMAGE_CHW = (3, 36, 64)
"""The same image channels first ``(C, H, W)``, as the models read it."""
CRASH_STEP_2S = 7
"""Index into ``collided`` for a crash within 2 s (8 steps of 0.25 s)."""
THRESHOLD_S = 2.0
"""The paper's decision threshold: ask for help if a crash may come within 2 s [V]."""
