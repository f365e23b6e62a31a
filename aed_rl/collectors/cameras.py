"""Fast offscreen rendering of several MuJoCo cameras into one side-by-side image.

Each :class:`CameraRig` owns one ``mujoco.Renderer`` and therefore one GL
context, which the renderer makes current before every draw: several envs in
one process each draw their own scene (sharing a context draws whichever scene
was bound last, or black frames).

Shadows, reflections and multisampling are switched off: on a CPU (Mesa) the
4096-px shadow map and the multisampled buffer dominate the cost of a 64-px
frame (measured here: 166 ms -> 11-15 ms for two views).
"""
from __future__ import annotations

import atexit
import os
import weakref
from collections.abc import Sequence

import numpy as np
import torch

from aed_rl.collectors.rendering import rendering_unavailable

__all__ = ["CameraRig"]


class CameraRig:
    """Renders ``cameras`` of a MuJoCo model and concatenates them along the width.

    Args:
        model: the ``mujoco.MjModel`` to draw (its offscreen multisampling is
            switched off in place).
        cameras: camera names, left to right in the output image.
        size: side ``S`` of each square view, in pixels.

    Keyword Args:
        flip: camera names rendered upside down by the model (both image axes
            are flipped back), e.g. Meta-World's ``corner``.

    Output:
        ``uint8 (3, S, len(cameras) * S)`` (CHW, TorchRL's VLA image layout).

    Examples:
        >>> from aed_rl.collectors.rendering import select_mujoco_gl
        >>> _ = select_mujoco_gl()
        >>> import mujoco
        >>> xml = ('<mujoco><worldbody><light pos="0 0 2"/><camera name="a" pos="0 -1 0.3" '
        ...        'xyaxes="1 0 0 0 0 1"/><camera name="b" pos="1 0 0.3" xyaxes="0 1 0 0 0 1"/>'
        ...        '<geom type="box" size=".1 .2 .1" rgba="1 0 0 1"/></worldbody></mujoco>')
        >>> model = mujoco.MjModel.from_xml_string(xml)
        >>> data = mujoco.MjData(model)
        >>> rig = CameraRig(model, ["a", "b"], size=16)
        >>> rig.render(data).shape
        torch.Size([3, 16, 32])
        >>> rig.close()
    """

    def __init__(self, model, cameras: Sequence[str], size: int, *, flip: Sequence[str] = ()) -> None:
        import mujoco

        if not isinstance(size, int) or size < 1:
            raise ValueError(f"CameraRig: size must be a positive int, got {size!r}")
        names = [model.camera(i).name for i in range(model.ncam)]
        unknown = [c for c in cameras if c not in names]
        if unknown or not cameras:
            raise ValueError(f"CameraRig: unknown cameras {unknown or cameras}; the model has {names}")
        self.cameras = tuple(cameras)
        self.size = size
        self._flip = {c: c in set(flip) for c in self.cameras}
        # Must be set before the renderer builds its GL context from the model.
        model.vis.quality.offsamples = 0
        _check_backend(mujoco)
        try:
            self._renderer = mujoco.Renderer(model, height=size, width=size)
        except Exception as err:  # mujoco raises FatalError/RuntimeError/ImportError by backend
            self._renderer = None
            raise rendering_unavailable(err) from err
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        # A renderer garbage-collected after EGL shut down at exit raises noisy errors.
        atexit.register(_close_if_alive, weakref.ref(self))
        self._buffer = np.empty((size, size * len(self.cameras), 3), dtype=np.uint8)

    def render(self, data) -> torch.Tensor:
        """Draws every camera for the state in ``data`` (a ``mujoco.MjData``)."""
        s = self.size
        for i, camera in enumerate(self.cameras):
            self._renderer.update_scene(data, camera=camera)
            view = self._renderer.render()
            if self._flip[camera]:
                view = view[::-1, ::-1]
            self._buffer[:, i * s:(i + 1) * s] = view
        return torch.from_numpy(self._buffer).permute(2, 0, 1).contiguous()

    def close(self) -> None:
        """Frees the GL context (safe to call twice)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _check_backend(mujoco) -> None:
    """MuJoCo binds its GL backend at import: catch an import that came before ``MUJOCO_GL`` was set."""
    from mujoco import gl_context

    wanted = os.environ.get("MUJOCO_GL")
    bound = getattr(gl_context.GLContext, "__module__", "").rsplit(".", 1)[-1]
    if wanted in ("egl", "osmesa") and bound != wanted:
        raise rendering_unavailable(
            f"mujoco was imported before MUJOCO_GL={wanted} was chosen and is bound to {bound or 'no backend'}; "
            "import aed_rl (or set MUJOCO_GL) before importing mujoco"
        )


def _close_if_alive(ref: "weakref.ref[CameraRig]") -> None:
    rig = ref()
    if rig is not None:
        rig.close()
