"""Pixel DeepMind Control env: action repeat, episode length in env steps, fast render, background mask."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before mujoco/dm_control load GL

import gymnasium
import mujoco
import numpy as np

from btrl.errors import ConfigError, close_matches

# The six tasks of the report (Dreamer / CVRL / BTRL benchmarks).
TASKS = ("cheetah_run", "cartpole_swingup", "walker_run", "pendulum_swingup", "hopper_hop", "cup_catch")
_ALIASES = {"cup_catch": ("ball_in_cup", "catch")}
# The plane the agent stands on: `floor` in most domains, `ground` in cheetah, ball_in_cup, finger, fish, ...
BACKGROUND_GEOMS = ("floor", "ground")


EGL_CUDA_DEVICE_NV = 0x323A  # EGL_NV_device_cuda's attribute: an EGL device's CUDA ordinal


def egl_cuda_ordinals() -> list[int] | None:
    """The CUDA ordinal of each EGL device, in EGL's order (-1: none, e.g. Mesa's software device); None where
    EGL or its NV extension cannot be asked. Plain ctypes: loading PyOpenGL's EGL here would fix its platform."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("EGL")
    if name is None:
        return None
    try:
        egl = ctypes.CDLL(name)
        egl.eglGetProcAddress.restype, egl.eglGetProcAddress.argtypes = ctypes.c_void_p, [ctypes.c_char_p]
        query_address = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
        attrib_address = egl.eglGetProcAddress(b"eglQueryDeviceAttribEXT")
        if not query_address or not attrib_address:
            return None
        query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
                                 ctypes.POINTER(ctypes.c_int))(query_address)
        attrib = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p, ctypes.c_int,
                                  ctypes.POINTER(ctypes.c_ssize_t))(attrib_address)
        devices, count = (ctypes.c_void_p * 32)(), ctypes.c_int(0)
        if not query(32, devices, ctypes.byref(count)):
            return None
        ordinals = []
        for i in range(count.value):
            value = ctypes.c_ssize_t(-1)
            ordinals.append(int(value.value) if attrib(devices[i], EGL_CUDA_DEVICE_NV, ctypes.byref(value)) else -1)
        egl.eglGetError()  # clears the BAD_ATTRIBUTE a non-NVIDIA device leaves, which dm_control would read
        return ordinals
    except (OSError, AttributeError):
        return None


def egl_device_id(cuda_index: int, ordinals: list[int] | None) -> int | None:
    """The EGL device that renders on CUDA device `cuda_index`: the one EGL names with that CUDA ordinal (EGL's
    order need not be CUDA's: it differs on some multi-GPU nodes); `cuda_index` itself where EGL cannot be asked;
    None where EGL lists no such device (dm_control then takes the first device that works)."""
    if ordinals is None:
        return cuda_index
    return ordinals.index(cuda_index) if cuda_index in ordinals else None


def render_on_gpu(cuda_index: int | None, environ: dict | None = None,
                  ordinals: list[int] | None = None) -> str | None:
    """Make MuJoCo's EGL render on the training GPU: set MUJOCO_EGL_DEVICE_ID when unset (a value given stands).

    cuda_index: the training device's CUDA ordinal (as this process sees it, after CUDA_VISIBLE_DEVICES), None
    on a CPU. Must run before dm_control is imported: its EGL display is made then. Returns the value in effect.
    """
    environ = os.environ if environ is None else environ
    if cuda_index is None or environ.get("MUJOCO_GL", "egl") != "egl":
        return environ.get("MUJOCO_EGL_DEVICE_ID")
    if "MUJOCO_EGL_DEVICE_ID" not in environ:
        device_id = egl_device_id(cuda_index, egl_cuda_ordinals() if ordinals is None else ordinals)
        if device_id is not None:
            environ["MUJOCO_EGL_DEVICE_ID"] = str(device_id)
    return environ.get("MUJOCO_EGL_DEVICE_ID")


def _suite_tasks() -> dict[str, tuple[str, str]]:
    from dm_control import suite

    return {f"{domain}_{task}": (domain, task) for domain, task in suite.ALL_TASKS}


def list_tasks() -> list[str]:
    """All valid task names: the report's aliases plus every `domain_task` of dm_control's suite."""
    return sorted(set(_suite_tasks()) | set(_ALIASES))


def resolve_task(task: str) -> tuple[str, str]:
    """(domain, task) of dm_control's suite for a btrl task name; ConfigError if unknown."""
    if task in _ALIASES:
        return _ALIASES[task]
    suite_tasks = _suite_tasks()
    if task in suite_tasks:
        return suite_tasks[task]
    valid = list_tasks()
    raise ConfigError(f"unknown task {task!r}{close_matches(str(task), valid)}; "
                      f"valid tasks: {', '.join(valid)}")


def flatten_observation(observation: dict) -> np.ndarray:
    """dm_control's observation dict as one float32 vector, its entries in the task's order."""
    return np.concatenate([np.asarray(v, np.float32).ravel() for v in observation.values()])


def observation_names(spec: dict) -> list[str]:
    """Names of the entries of `flatten_observation`, from the task's observation spec: 'position[0]', ..."""
    return [f"{key}[{i}]" for key, v in spec.items() for i in range(int(np.prod(v.shape, dtype=int)))]


class _Renderer:
    """Renders one camera at (size, size) into a persistent scene, optionally with the background mask.

    With the mask, the RGB image and the segmentation image are drawn side by side into one framebuffer and
    read back with a single `mjr_readPixels`: one GPU/llvmpipe sync instead of two.
    """

    def __init__(self, physics, size: int, camera: int, segmentation: bool):
        from dm_control.mujoco import wrapper

        model = physics.model
        width, height = model.vis.global_.offwidth, model.vis.global_.offheight
        if size > min(width, height):
            raise ConfigError(f"size={size} exceeds the model's offscreen framebuffer ({width}x{height})")
        if not -1 <= camera < model.ncam:
            raise ConfigError(f"camera={camera} is not valid for this task: it has cameras "
                              f"0..{model.ncam - 1} (or -1, the free camera)")
        self._physics = physics
        self._size = size
        self._segmentation = segmentation
        self._side_by_side = segmentation and 2 * size <= width
        self._scene = wrapper.MjvScene(model=model)
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        if camera == -1:
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            mujoco.mjv_defaultFreeCamera(model.ptr, self._camera)
        else:
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._camera.fixedcamid = camera
        self._rect_rgb = mujoco.MjrRect(0, 0, size, size)
        self._rect_seg = mujoco.MjrRect(size if self._side_by_side else 0, 0, size, size)
        self._rect_both = mujoco.MjrRect(0, 0, 2 * size, size)
        self._buffer = np.empty((size, 2 * size if self._side_by_side else size, 3), np.uint8)
        self._seg_buffer = np.empty((size, size, 3), np.uint8)
        names = {model.id2name(i, "geom") for i in range(model.ngeom)}
        self._background_geoms = {model.name2id(n, "geom") for n in BACKGROUND_GEOMS if n in names}
        self._background_segids = np.zeros(0, np.int32)
        self.mask: np.ndarray | None = None  # (H, W) bool, True on background; set by render()
        with physics.contexts.gl.make_current() as ctx:
            ctx.call(mujoco.mjr_setBuffer, mujoco.mjtFramebuffer.mjFB_OFFSCREEN, physics.contexts.mujoco.ptr)

    def _draw(self) -> None:
        """The OpenGL calls: must run on the GL context's thread."""
        con = self._physics.contexts.mujoco.ptr
        mujoco.mjr_render(self._rect_rgb, self._scene, con)
        if not self._segmentation:
            mujoco.mjr_readPixels(self._buffer, None, self._rect_rgb, con)
            return
        if not self._side_by_side:
            mujoco.mjr_readPixels(self._buffer, None, self._rect_rgb, con)
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(self._rect_seg, self._scene, con)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        if self._side_by_side:
            mujoco.mjr_readPixels(self._buffer, None, self._rect_both, con)
        else:
            mujoco.mjr_readPixels(self._seg_buffer, None, self._rect_seg, con)

    def _update_background_segids(self) -> None:
        """Scene ids (+1, as in the id colours) of the floor geom; the scene's geom order can change."""
        if not self._background_geoms:
            return
        geoms = self._scene.geoms

        def is_background(k: int) -> bool:
            return geoms[k].objtype == mujoco.mjtObj.mjOBJ_GEOM and geoms[k].objid in self._background_geoms

        if len(self._background_segids) and all(is_background(s - 1) for s in self._background_segids):
            return
        self._background_segids = np.array(
            [k + 1 for k in range(self._scene.ngeom) if is_background(k)], np.int32)

    def render(self) -> np.ndarray:
        """(size, size, 3) uint8 RGB of the current physics state; sets `self.mask` with segmentation."""
        physics = self._physics
        mujoco.mjv_updateScene(physics.model.ptr, physics.data.ptr, self._option, self._perturb, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        with physics.contexts.gl.make_current() as ctx:
            ctx.call(self._draw)
        image = self._buffer[::-1]  # OpenGL's first row is the bottom one
        rgb = np.ascontiguousarray(image[:, :self._size])
        if self._segmentation:
            seg = image[:, self._size:] if self._side_by_side else self._seg_buffer[::-1]
            ids = seg[..., 0].astype(np.int32)  # the id colour: segid + 1, 0 where nothing is drawn (skybox)
            if self._scene.ngeom >= 255:
                ids |= (seg[..., 1].astype(np.int32) << 8) | (seg[..., 2].astype(np.int32) << 16)
            self._update_background_segids()
            is_background = np.zeros(self._scene.ngeom + 2, bool)
            is_background[0] = True
            is_background[self._background_segids] = True
            self.mask = is_background[ids]
        return rgb

    def close(self) -> None:
        self._scene.free()


class DMCEnv(gymnasium.Env):
    """A dm_control suite task from pixels: obs (size, size, 3) uint8, action [-1, 1]^n, clean background.

    `episode_length` and the step counter count environment (physics control) steps, action repeat included.
    With `segmentation=True` each render also computes `background_mask` (skybox + floor pixels).
    """

    metadata = {"render_modes": ["rgb_array"]}
    render_mode = "rgb_array"
    videos: tuple[str, ...] = ()

    def __init__(self, task: str, seed: int = 0, size: int = 64, action_repeat: int = 2, camera: int = 0,
                 episode_length: int = 1000, segmentation: bool = False):
        from dm_control import suite

        domain, name = resolve_task(task)
        if action_repeat < 1 or episode_length < 1 or size < 1:
            raise ConfigError(f"action_repeat, episode_length and size must be >= 1, got {action_repeat}, "
                              f"{episode_length}, {size}")
        self.task = task
        self._action_repeat = int(action_repeat)
        self._episode_length = int(episode_length)
        # We count the episode ourselves (in env steps), so dm_control's own time limit is switched off.
        self._env = suite.load(domain, name, task_kwargs={"random": seed, "time_limit": float("inf")})
        self.physics = self._env.physics
        quality = self.physics.model.vis.quality
        # Read when the GL context is made (on first render): 3-4x faster at 64 px, no visible change.
        quality.shadowsize, quality.offsamples = 256, 0
        self._renderer = _Renderer(self.physics, size, camera, segmentation)
        spec = self._env.action_spec()
        self._low = np.broadcast_to(spec.minimum, spec.shape).astype(np.float64)
        self._high = np.broadcast_to(spec.maximum, spec.shape).astype(np.float64)
        self._rescale = not (np.all(self._low == -1) and np.all(self._high == 1))
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, spec.shape, np.float32)
        self.state_names = observation_names(self._env.observation_spec())  # of info["observation"]
        self.observation_space = gymnasium.spaces.Box(0, 255, (size, size, 3), np.uint8)
        fps = 1.0 / (self._env.control_timestep() * self._action_repeat)  # agent steps per simulated second
        self.metadata = {**self.metadata, "render_fps": fps}
        self.env_steps = 0
        self._done = True
        self._last_obs: np.ndarray | None = None

    @property
    def background_mask(self) -> np.ndarray | None:
        """(H, W) bool, True on skybox and floor pixels of the last observation (segmentation only)."""
        return self._renderer.mask

    def _info(self, time_step) -> dict:
        # "observation": the task's state vector as state-based agents see it (e.g. cartpole: cart position,
        # cos/sin of the pole angle, velocities), the target of the latent-state probes.
        return {"state": self.physics.get_state().copy(), "observation": flatten_observation(time_step.observation),
                "video": "none", "frame": -1}

    def _observe(self) -> np.ndarray:
        self._last_obs = self._renderer.render()
        return self._last_obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; `seed` reseeds the task's initial-state randomness."""
        super().reset(seed=seed)
        if seed is not None:
            # dm_control offers no setter; the task draws all its randomness from this RandomState.
            self._env.task._random = np.random.RandomState(seed)
        time_step = self._env.reset()
        self.env_steps = 0
        self._done = False
        return self._observe(), self._info(time_step)

    def step(self, action):
        """One agent step = `action_repeat` env steps with the same action; rewards are summed."""
        if self._done:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action shape {action.shape} != {self.action_space.shape}")
        if self._rescale:
            action = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        reward = 0.0
        for _ in range(self._action_repeat):
            time_step = self._env.step(action)
            reward += time_step.reward or 0.0
            self.env_steps += 1
            if time_step.last() or self.env_steps >= self._episode_length:
                break
        terminated = bool(time_step.last() and time_step.discount == 0)
        truncated = not terminated and (time_step.last() or self.env_steps >= self._episode_length)
        self._done = terminated or truncated
        return self._observe(), reward, terminated, truncated, self._info(time_step)

    def render(self) -> np.ndarray | None:
        """The last observation."""
        return self._last_obs

    def close(self) -> None:
        self._renderer.close()
        self.physics.free()
