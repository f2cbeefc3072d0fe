"""physiflow: humanoid robot learning — imitation learning, PPO, VLA models, and the
triple-system hierarchy — as one tested stack that runs on a laptop CPU."""

import os
import sys

__version__ = "0.1.0"

# Offscreen rendering (cameras, videos) on a Linux machine without a display: MuJoCo picks
# its OpenGL backend when it is imported, and without one a camera fails to render. EGL
# (Mesa's software renderer where there is no GPU) works headless; a user's choice wins.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
