"""``pyrender``: offscreen OpenGL rendering with pyrender.

The GL platform is ``PYOPENGL_PLATFORM`` when it is set; otherwise EGL is tried first (GPU or
Mesa's software EGL) and OSMesa second, each probed in a short subprocess because PyOpenGL fixes
its platform at first import. On EGL the context is made on a GPU when the machine has one
(:func:`gpu_egl_device`: an NVIDIA device, the CUDA device torch uses, else the first device
that is not Mesa's software one), unless ``EGL_DEVICE_ID`` says which; :attr:`PyrenderRenderer.device`
is what the context draws with (``GL_RENDERER``, e.g. ``llvmpipe (LLVM 15.0.6, 256 bits)``). One :class:`pyrender.OffscreenRenderer` (one GL context) and one
scene (camera, lights) serve the whole run; per sample only the mesh node is swapped. Only the
offscreen renderer is used (pyrender's viewer needs a display).

The look matches ``soft``: a light clay material (or the model's vertex colours), a key light
from the camera's upper left, a fill light and ambient light, a white background, 4x MSAA.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from semantify.errors import RendererError
from semantify.interfaces import Renderer
from semantify.render import AMBIENT, DEFAULT_BACKGROUND, DEFAULT_COLOR, FILL_LIGHT, KEY_LIGHT, vertex_batch
from semantify.render.camera import Camera

PLATFORMS = ("egl", "osmesa")
_PROBE = (
    "import os, sys; os.environ['PYOPENGL_PLATFORM'] = sys.argv[1]; import pyrender; "
    "r = pyrender.OffscreenRenderer(8, 8); s = pyrender.Scene(); "
    "s.add(pyrender.PerspectiveCamera(yfov=0.5)); r.render(s); r.delete()"
)
_chosen_platform: str | None = None
#: EGL device extensions: an NVIDIA GPU (with its CUDA device number), Mesa's software device
EGL_NV_CUDA, EGL_MESA_SOFTWARE = "EGL_NV_device_cuda", "EGL_MESA_device_software"
_EGL_EXTENSIONS, _EGL_CUDA_DEVICE_NV = 0x3055, 0x323A
#: pyrender light intensity per unit of the shared Lambert weights (matched to `soft` by eye and mean)
LIGHT_SCALE = 1.3


def probe_platform(platform: str, timeout: float = 60.0) -> str | None:
    """``None`` if an offscreen context starts on ``platform``, else the reason it does not."""
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE, platform], capture_output=True, text=True, timeout=timeout
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    if done.returncode == 0:
        return None
    lines = [ln for ln in (done.stderr or "").strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit status {done.returncode}"


def choose_platform() -> str:
    """The GL platform to use: ``PYOPENGL_PLATFORM`` if set, else the first of EGL, OSMesa that starts."""
    global _chosen_platform
    env = os.environ.get("PYOPENGL_PLATFORM", "").strip()
    if env:
        return env
    if _chosen_platform is not None:
        return _chosen_platform
    if "OpenGL" in sys.modules:  # PyOpenGL already chose (its default, GLX); keep it
        return ""
    reasons = []
    for platform in PLATFORMS:
        why = probe_platform(platform)
        if why is None:
            os.environ["PYOPENGL_PLATFORM"] = platform
            _chosen_platform = platform
            return platform
        reasons.append(f"{platform}: {why}")
    raise RendererError(
        "no offscreen OpenGL context could start (" + "; ".join(reasons) + "); install EGL or OSMesa "
        "(Debian: apt-get install libegl1 libgl1-mesa-dri, or libosmesa6 with PyOpenGL>=3.1.4), set "
        "PYOPENGL_PLATFORM=egl|osmesa, or use --renderer soft"
    )


def gpu_egl_device(devices: Sequence[tuple[str, int | None]], cuda_device: int = 0) -> int | None:
    """Which EGL device pyrender should draw on, given each device's ``(extensions, CUDA device
    number or None)``: the NVIDIA device of ``cuda_device`` (the one torch uses), else the first
    NVIDIA device, else the first that is not Mesa's software device; ``None`` when there is no
    GPU (pyrender's default, device 0, is then used)."""
    nvidia = [i for i, (ext, _) in enumerate(devices) if EGL_NV_CUDA in ext.split()]
    same = [i for i in nvidia if devices[i][1] == cuda_device]
    if same or nvidia:
        return (same or nvidia)[0]
    hardware = [i for i, (ext, _) in enumerate(devices) if EGL_MESA_SOFTWARE not in ext.split()]
    return hardware[0] if hardware and len(hardware) < len(devices) else None


def egl_devices() -> list[tuple[str, int | None]]:
    """The EGL devices of this machine as :func:`gpu_egl_device` takes them (call on EGL only)."""
    import ctypes

    from pyrender.platforms import egl

    out: list[tuple[str, int | None]] = []
    for device in egl.query_devices():
        raw = getattr(device, "_display", None)
        text = egl._eglQueryDeviceStringEXT(raw, _EGL_EXTENSIONS) if raw is not None else None
        ext = text.decode("ascii", "replace") if text else ""
        cuda = None
        if EGL_NV_CUDA in ext.split():
            query = egl._get_egl_func("eglQueryDeviceAttribEXT", egl.egl.EGLBoolean, egl._EGLDeviceEXT,
                                      egl.egl.EGLint, ctypes.POINTER(ctypes.c_long))
            value = ctypes.c_long(-1)
            if query is not None and query(raw, _EGL_CUDA_DEVICE_NV, ctypes.byref(value)):
                cuda = int(value.value)
        out.append((ext, cuda))
    return out


def _choose_egl_device() -> None:
    """Point pyrender at the GPU's EGL device (``EGL_DEVICE_ID``, which pyrender reads) unless it is set."""
    if os.environ.get("EGL_DEVICE_ID", "").strip():
        return
    try:
        index = gpu_egl_device(egl_devices(), _torch_cuda_device())
    except Exception:  # noqa: BLE001 - no device query extension: pyrender's default device
        return
    if index is not None:
        os.environ["EGL_DEVICE_ID"] = str(index)


def _torch_cuda_device() -> int:
    """The CUDA device torch uses, when torch is loaded and has one (else 0)."""
    torch = sys.modules.get("torch")
    try:
        return int(torch.cuda.current_device()) if torch is not None and torch.cuda.is_available() else 0
    except Exception:  # noqa: BLE001
        return 0


def preload_triton() -> None:
    """Import Triton (if installed) before PyOpenGL loads Mesa.

    Mesa's software GL (llvmpipe) and Triton each carry an LLVM; importing Triton after Mesa
    has loaded its LLVM crashes the process (a segmentation fault when open_clip imports
    torchvision, which imports torch._dynamo and Triton). The other order is fine.
    """
    import importlib.util

    if "triton" in sys.modules or importlib.util.find_spec("triton") is None:
        return
    try:
        import triton  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken Triton only matters to code that uses it
        pass


def _light_pose(direction: Sequence[float]) -> np.ndarray:
    """Pose (in the camera's frame) of a directional light shining along ``-direction``."""
    z = np.asarray(direction, np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, y, z
    return pose


class PyrenderRenderer(Renderer):
    """Offscreen OpenGL (pyrender; EGL, else OSMesa) with one GL context for the whole run."""

    name = "pyrender"

    def __init__(
        self,
        color: Sequence[float] = DEFAULT_COLOR,
        background: Sequence[float] = DEFAULT_BACKGROUND,
        platform: str | None = None,
    ):
        self.color = tuple(float(c) for c in color)
        self.background = tuple(float(c) for c in background)
        if platform:
            os.environ["PYOPENGL_PLATFORM"] = platform
        self.platform = choose_platform()
        self._renderer = None
        self._scene = None
        self._camera_node = None
        self._size = None
        #: what the GL context draws with (``GL_RENDERER``), once it has started
        self.device = ""

    @property
    def options(self) -> dict[str, Any]:
        return {"color": list(self.color), "background": list(self.background)}

    # -- GL state ----------------------------------------------------------------------------
    def _ensure(self, size: int):
        # before pyrender: with OSMesa, importing PyOpenGL already loads Mesa (and its LLVM)
        preload_triton()
        try:
            import pyrender
        except Exception as exc:  # noqa: BLE001 - ImportError, or PyOpenGL failing to load a platform
            raise RendererError(f"pyrender cannot start ({exc}); install EGL/OSMesa or use --renderer soft") from None
        if self._renderer is None:
            if self.platform == "egl":
                _choose_egl_device()
            try:
                self._renderer = pyrender.OffscreenRenderer(size, size)
                from OpenGL.GL import GL_RENDERER, glGetString

                name = glGetString(GL_RENDERER)
                self.device = name.decode("ascii", "replace") if isinstance(name, bytes) else str(name or "")
            except Exception as exc:  # noqa: BLE001
                raise RendererError(
                    f"no OpenGL context on platform {self.platform or 'default'!r} ({exc}); "
                    "set PYOPENGL_PLATFORM=egl or osmesa, or use --renderer soft"
                ) from None
            self._size = size
        elif self._size != size:
            self._renderer.viewport_width = size
            self._renderer.viewport_height = size
            self._size = size
        if self._scene is None:
            # pyrender's PBR shading divides diffuse light by pi; scale so intensities act as Lambert weights
            self._scene = pyrender.Scene(bg_color=[*self.background, 1.0], ambient_light=[AMBIENT] * 3)
            self._camera_node = self._scene.add(pyrender.PerspectiveCamera(yfov=0.5, aspectRatio=1.0))
            for direction, intensity in (KEY_LIGHT, FILL_LIGHT):
                light = pyrender.DirectionalLight(color=np.ones(3), intensity=float(intensity) * LIGHT_SCALE)
                self._scene.add(light, pose=_light_pose(direction), parent_node=self._camera_node)
        return pyrender

    def _set_camera(self, pyrender, camera: Camera) -> None:
        self._camera_node.camera = pyrender.PerspectiveCamera(
            yfov=camera.yfov, znear=camera.znear, zfar=camera.zfar, aspectRatio=1.0
        )
        self._scene.set_pose(self._camera_node, camera.camera_to_world())

    def render(self, vertices, faces, cameras, size=224, colors=None) -> np.ndarray:
        import torch

        from semantify.render.soft import vertex_normals

        pyrender = self._ensure(int(size))
        v = vertex_batch(vertices)
        f = np.asarray(faces, np.int64)
        normals = vertex_normals(v, torch.as_tensor(f)).numpy()
        verts = v.numpy()
        color_0 = None
        if colors is not None:
            color_0 = np.asarray(colors, np.float32) / 255.0
            if color_0.shape != (verts.shape[1], 3):
                raise RendererError(f"colors must be (V, 3) uint8 for {verts.shape[1]} vertices")
            color_0 = np.concatenate([color_0, np.ones((len(color_0), 1), np.float32)], 1)
        base = [1.0, 1.0, 1.0, 1.0] if color_0 is not None else [*self.color, 1.0]
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=base, metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True
        )
        out = np.empty((len(verts), len(cameras), int(size), int(size), 3), np.uint8)
        for j, cam in enumerate(cameras):
            self._set_camera(pyrender, cam)
            for i in range(len(verts)):
                prim = pyrender.Primitive(
                    positions=verts[i], normals=normals[i], indices=f.astype(np.uint32),
                    color_0=color_0, material=material, mode=pyrender.constants.GLTF.TRIANGLES,
                )
                node = self._scene.add(pyrender.Mesh([prim]))
                try:
                    image, _ = self._renderer.render(self._scene)
                finally:
                    self._scene.remove_node(node)
                out[i, j] = image[..., :3]
        return out

    def close(self) -> None:
        if self._renderer is not None:
            try:
                self._renderer.delete()
            finally:
                self._renderer = None
                self._scene = None
