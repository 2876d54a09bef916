"""Headless MiniWorld set-up and an id render pass (MiniWorld has no instance masks).

The id pass draws the house once more into a small single-sample frame buffer with lighting
and textures off and linear fog forced to full strength, so every fragment takes the fog
colour, i.e. the id of what is drawn (floor, wall, ceiling, or one entity). Depth testing is
on, so the resulting map is occlusion-exact: an entity's box is the extent of its visible
pixels and it is visible when enough pixels survive.
"""

from __future__ import annotations

import contextlib
import io
from ctypes import POINTER, byref
from dataclasses import dataclass
from typing import Any

import numpy as np

ID_NONE, ID_FLOOR, ID_WALL, ID_CEILING = 0, 1, 2, 3
ID_ENTITY0 = 4  # entity k (in the env's sorted entity order) is drawn with id 4 + k


def import_miniworld() -> Any:
    """Import MiniWorld for headless EGL rendering (pyglet must be told before its import)."""
    import os

    # llvmpipe's rasteriser threads cost more than they give at these sizes (and the
    # generator already runs one process per core); the variable must precede GL start-up.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    import pyglet

    pyglet.options["headless"] = True
    pyglet.options["debug_gl"] = False  # a glGetError after every call halves throughput
    try:
        import miniworld.miniworld as mw
    except Exception as e:  # missing EGL / Mesa gives ImportError or pyglet errors
        raise RuntimeError(
            "cannot start MiniWorld's headless renderer; install the system packages "
            "libegl1 libegl-mesa0 libgl1-mesa-dri libglu1-mesa (scripts/setup.sh does) "
            f"({type(e).__name__}: {e})"
        ) from e
    import miniworld.opengl as mw_gl

    if not getattr(mw_gl.Texture.load, "_finevln", False):
        mw_gl.Texture.load = classmethod(_load_texture)
    return mw


@dataclass(frozen=True)
class _GLTexture:
    target: int
    id: int
    width: int
    height: int


def _load_texture(cls: Any, tex_path: str) -> _GLTexture:
    """MiniWorld's ``Texture.load`` with the same GL calls, but decoding through PIL: pyglet's
    pure-Python pixel-format conversion took ~1 s per texture (14 s for a house)."""
    from PIL import Image
    from pyglet import gl

    img = Image.open(tex_path).convert("RGBA").transpose(Image.Transpose.FLIP_TOP_BOTTOM)  # GL rows bottom-up
    w, h = img.size
    tex = gl.GLuint(0)
    gl.glGenTextures(1, byref(tex))
    gl.glEnable(gl.GL_TEXTURE_2D)
    gl.glBindTexture(gl.GL_TEXTURE_2D, tex)
    gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGB, w, h, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, img.tobytes())
    gl.glHint(gl.GL_GENERATE_MIPMAP_HINT, gl.GL_NICEST)
    gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    return _GLTexture(gl.GL_TEXTURE_2D, int(tex.value), w, h)


_load_texture._finevln = True  # type: ignore[attr-defined]


@contextlib.contextmanager
def quiet() -> Any:
    """MiniWorld prints frame-buffer fallbacks on stdout; keep them out of progress bars."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


class IdRenderer:
    """Renders a (H, W) int32 id map of a MiniWorld world from the agent's camera."""

    def __init__(self, width: int, height: int) -> None:
        from pyglet import gl

        self.gl = gl
        self.width, self.height = width, height
        self.fbo = gl.GLuint(0)
        gl.glGenFramebuffers(1, byref(self.fbo))
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        color = gl.GLuint(0)
        gl.glGenRenderbuffers(1, byref(color))
        gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, color)
        gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, gl.GL_RGBA8, width, height)
        gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_RENDERBUFFER, color)
        depth = gl.GLuint(0)
        gl.glGenRenderbuffers(1, byref(depth))
        gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, depth)
        gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, gl.GL_DEPTH_COMPONENT24, width, height)
        gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, gl.GL_DEPTH_ATTACHMENT, gl.GL_RENDERBUFFER, depth)
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, 0)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"id frame buffer incomplete (status {status})")
        self._pixels = np.zeros((height, width, 3), dtype=np.uint8)
        self._list = 0

    def _set_id(self, code: int) -> None:
        gl = self.gl
        gl.glFogfv(gl.GL_FOG_COLOR, (gl.GLfloat * 4)((code & 255) / 255.0, ((code >> 8) & 255) / 255.0, 0.0, 1.0))

    def compile(self, world: Any, entities: list[Any]) -> None:
        """Record the id scene (all static here) into a display list of its own."""
        gl = self.gl
        world.shadow_window.switch_to()
        if self._list:
            gl.glDeleteLists(self._list, 1)
        self._list = gl.glGenLists(1)
        gl.glNewList(self._list, gl.GL_COMPILE)
        for room in world.rooms:
            self._set_id(ID_FLOOR)
            _polygon(gl, room.floor_verts)
            if not room.no_ceiling:
                self._set_id(ID_CEILING)
                _polygon(gl, room.ceil_verts)
            self._set_id(ID_WALL)
            gl.glBegin(gl.GL_QUADS)
            for v in room.wall_verts:
                gl.glVertex3f(*v)
            gl.glEnd()
        for k, ent in enumerate(entities):
            self._set_id(ID_ENTITY0 + k)
            ent.render()
            gl.glDisable(gl.GL_TEXTURE_2D)
        gl.glEndList()

    def render(self, world: Any) -> np.ndarray:
        if not self._list:
            raise RuntimeError("IdRenderer.render before compile")
        gl = self.gl
        agent = world.agent
        world.shadow_window.switch_to()
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        gl.glViewport(0, 0, self.width, self.height)
        gl.glDisable(gl.GL_MULTISAMPLE)
        gl.glClearColor(0.0, 0.0, 0.0, 1.0)
        gl.glClearDepth(1.0)
        gl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
        gl.glMatrixMode(gl.GL_PROJECTION)
        gl.glLoadIdentity()
        gl.gluPerspective(agent.cam_fov_y, self.width / float(self.height), 0.04, 100.0)
        gl.glMatrixMode(gl.GL_MODELVIEW)
        gl.glLoadIdentity()
        eye = agent.cam_pos
        gl.gluLookAt(*eye, *(eye + agent.cam_dir), 0.0, 1.0, 0.0)
        gl.glDisable(gl.GL_LIGHTING)
        gl.glDisable(gl.GL_TEXTURE_2D)
        gl.glEnable(gl.GL_FOG)
        gl.glFogi(gl.GL_FOG_MODE, gl.GL_LINEAR)
        # fog factor (end - c) / (end - start) = -c <= 0 for every fragment: pure fog colour
        gl.glFogf(gl.GL_FOG_START, -1.0)
        gl.glFogf(gl.GL_FOG_END, 0.0)
        try:
            gl.glCallList(self._list)
        finally:
            gl.glDisable(gl.GL_FOG)
            gl.glEnable(gl.GL_LIGHTING)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        gl.glReadPixels(0, 0, self.width, self.height, gl.GL_RGB, gl.GL_UNSIGNED_BYTE,
                        self._pixels.ctypes.data_as(POINTER(gl.GLubyte)))
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, 0)
        px = np.flip(self._pixels, axis=0)
        return px[..., 0].astype(np.int32) | (px[..., 1].astype(np.int32) << 8)


def _polygon(gl: Any, verts: np.ndarray) -> None:
    gl.glBegin(gl.GL_POLYGON)
    for v in verts:
        gl.glVertex3f(*v)
    gl.glEnd()


def boxes_from_ids(ids: np.ndarray, num_entities: int, min_pixels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-entity pixel xyxy (exclusive max), visibility and pixel counts from an id map."""
    boxes = np.zeros((num_entities, 4), dtype=np.float32)
    counts = np.zeros(num_entities, dtype=np.int64)
    rows, cols = np.nonzero(ids >= ID_ENTITY0)
    if len(rows):
        k = ids[rows, cols] - ID_ENTITY0
        keep = k < num_entities
        rows, cols, k = rows[keep], cols[keep], k[keep]
        counts = np.bincount(k, minlength=num_entities)[:num_entities]
        for j in np.nonzero(counts)[0]:
            m = k == j
            boxes[j] = (cols[m].min(), rows[m].min(), cols[m].max() + 1, rows[m].max() + 1)
    visible = counts >= min_pixels
    boxes[~visible] = 0.0
    return boxes, visible, counts
