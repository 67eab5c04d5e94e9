"""Meta-World's name for the shared GL backend module (`collage.envs.gl`)."""

from collage.envs.gl import (
    DEBIAN_PACKAGES,
    NO_RENDER,
    RENDER_BACKENDS,
    RenderingUnavailable,
    check_can_render,
    configure_process,
    how_to_fix,
    import_mujoco,
    render_backend,
    rendering_available,
)

__all__ = [
    "DEBIAN_PACKAGES",
    "NO_RENDER",
    "RENDER_BACKENDS",
    "RenderingUnavailable",
    "check_can_render",
    "configure_process",
    "how_to_fix",
    "import_mujoco",
    "render_backend",
    "rendering_available",
]
