"""The one place that chooses the OpenGL platform for offscreen rendering.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported: unset, on Linux it
picks GLFW, which needs a display. :func:`choose_gl` is called by the CLI before a video
is made and by the video sink before it makes a renderer; nothing chooses GL as a side
effect of an import.
"""

from __future__ import annotations

import os
import sys

#: The platform used when the user has not chosen one: EGL renders headless (with Mesa
#: on machines without a GPU).
DEFAULT_GL = "egl"


def user_choice() -> str | None:
    """The user's ``MUJOCO_GL``, or None when unset or empty."""
    return os.environ.get("MUJOCO_GL") or None


def choose_gl() -> str:
    """Make offscreen rendering use the user's ``MUJOCO_GL``, or EGL when none is set.

    Before mujoco is imported this sets ``MUJOCO_GL`` for the process. If mujoco was
    already imported without a choice (the physics world imports it), mujoco picked GLFW;
    on Linux its context class is then switched to EGL, as setting the variable before
    the import would have done. Calling it again changes nothing.

    Returns:
      The platform in force: the user's value, or "egl".
    """
    chosen = user_choice()
    if chosen is not None:
        return chosen
    if "mujoco" not in sys.modules:
        os.environ["MUJOCO_GL"] = DEFAULT_GL
        return DEFAULT_GL
    from mujoco.rendering.classic import gl_context

    if getattr(gl_context, "_MUJOCO_GL", DEFAULT_GL) == "" and sys.platform.startswith("linux"):
        try:
            from mujoco.egl import GLContext
        except (ImportError, AttributeError, OSError):
            return "glfw"
        gl_context.GLContext = GLContext
    return DEFAULT_GL
