"""Which OpenGL backend MuJoCo uses, chosen before `mujoco` is first imported.

Shared by the MuJoCo simulators (Meta-World, LIBERO). MuJoCo reads MUJOCO_GL once, at
import, and importing it with `egl` or `osmesa` fails outright when that library is
missing. So: a process that renders uses the user's MUJOCO_GL, else `egl` (Mesa's
llvmpipe software renderer works headless); a process that never renders uses `disable`,
which needs no GL library at all. Worker processes are started fresh (spawn/forkserver)
so each sets its own backend before importing mujoco.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import subprocess
import sys

from collage.errors import UserError

log = logging.getLogger(__name__)

RENDER_BACKENDS = ("egl", "osmesa", "glfw", "glx")
NO_RENDER = "disable"
DEBIAN_PACKAGES = {
    "egl": "libegl1 libopengl0 libegl-mesa0 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
}


class RenderingUnavailable(UserError):
    """Rendering was asked for but MuJoCo cannot create an OpenGL context here."""


def render_backend() -> str:
    """The backend a rendering process uses: $MUJOCO_GL if it names one, else `egl`."""
    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    return value if value in RENDER_BACKENDS else "egl"


def how_to_fix(backend: str) -> str:
    pkgs = DEBIAN_PACKAGES.get(backend)
    hint = f"on Debian/Ubuntu: `apt-get install -y {pkgs}`" if pkgs else "check the GL setup"
    other = "osmesa" if backend != "osmesa" else "egl"
    return (
        f"{hint}; or set MUJOCO_GL={other} (packages {DEBIAN_PACKAGES[other]}); or generate "
        "without images (--no-render) / evaluate a policy with no cameras"
    )


def _egl_libraries_present() -> bool:
    return all(ctypes.util.find_library(n) for n in ("EGL", "OpenGL"))


def configure_process(*, render: bool, only_this_job: bool = False) -> str:
    """Set MUJOCO_GL for this process if mujoco is not imported yet; return the backend.

    With `render=False`: a process that runs only non-rendering work (`only_this_job`,
    e.g. a worker) gets `disable`; otherwise an unset MUJOCO_GL becomes `egl` where its
    libraries exist (so a later render in the same process still works), else `disable`.
    """
    current = os.environ.get("MUJOCO_GL", "").strip().lower()
    if "mujoco" in sys.modules:
        return current or "glfw"
    if render:
        backend = render_backend()
    elif only_this_job:
        backend = NO_RENDER
    elif current:
        backend = current
    else:
        backend = "egl" if _egl_libraries_present() else NO_RENDER
    os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        # PyOpenGL must agree with MuJoCo, or its first GL call fails obscurely.
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def check_can_render(backend: str) -> None:
    """Raise `RenderingUnavailable` unless this process's MUJOCO_GL can render."""
    if backend not in RENDER_BACKENDS:
        raise RenderingUnavailable(
            f"rendering: this process imported mujoco with MUJOCO_GL={backend or 'unset'}, "
            f"which cannot render; set MUJOCO_GL=egl before importing mujoco ({how_to_fix('egl')})"
        )


def import_mujoco(backend: str) -> None:
    """Import mujoco; a GL library missing for `backend` becomes `RenderingUnavailable`."""
    if "mujoco" in sys.modules:
        return
    try:
        import mujoco  # noqa: F401
    except (ImportError, AttributeError, OSError) as err:
        # PyOpenGL reports a missing libOSMesa/libEGL as an AttributeError on import.
        raise RenderingUnavailable(
            f"MuJoCo cannot load its OpenGL backend MUJOCO_GL={backend} "
            f"({type(err).__name__}: {err}); {how_to_fix(backend)}"
        ) from err


_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
r = mujoco.Renderer(m, 8, 8)
r.update_scene(mujoco.MjData(m))
r.render()
r.close()
"""


def rendering_available(backend: str | None = None) -> tuple[bool, str]:
    """(ok, reason): can a fresh process render with `backend` (default: render_backend())?

    Runs a tiny render in a subprocess, so a missing library cannot break this process.
    """
    backend = backend or render_backend()
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return False, f"MUJOCO_GL={backend}: probe failed to run ({err})"
    if proc.returncode == 0:
        return True, f"MUJOCO_GL={backend} renders"
    last = (proc.stderr.strip().splitlines() or ["unknown error"])[-1]
    return False, f"MUJOCO_GL={backend} cannot render ({last}); {how_to_fix(backend)}"
