"""Watching and steering the PyBullet reference environment: headless video,
the keyboard leader and recording a flight as a leader-path file."""

from __future__ import annotations

import os
import sys
import time
from typing import Callable, Iterable, Mapping

import numpy as np
import pybullet

from ..outputs import atomic_path
from ..sim.paths import CODE_NONE, CODE_PITCH_DOWN, CODE_PITCH_UP, CODE_YAW_LEFT, CODE_YAW_RIGHT, LeaderPath

#: PyBullet key codes of the arrow keys, and which action each gives (SPEC 3.1).
ARROW_CODES = {
    pybullet.B3G_LEFT_ARROW: CODE_YAW_LEFT,  # yaw += turn
    pybullet.B3G_RIGHT_ARROW: CODE_YAW_RIGHT,  # yaw -= turn
    pybullet.B3G_UP_ARROW: CODE_PITCH_UP,  # pitch += turn
    pybullet.B3G_DOWN_ARROW: CODE_PITCH_DOWN,  # pitch -= turn
}
QUIT_KEYS = (ord("q"), pybullet.B3G_ESCAPE if hasattr(pybullet, "B3G_ESCAPE") else 27)


def _down(keys: Mapping[int, int], key: int) -> bool:
    return bool(keys.get(key, 0) & (pybullet.KEY_IS_DOWN | pybullet.KEY_WAS_TRIGGERED))


class KeyboardLeader:
    """Turns PyBullet keyboard events into one action code per step.

    Left/right change yaw, up/down pitch. Opposite keys held together cancel.
    A path has one code per step, so when a yaw key and a pitch key are both
    held the two alternate step by step (the leader turns diagonally at half
    rate on each axis).
    """

    def __init__(self):
        self._yaw_next = True

    def code(self, keys: Mapping[int, int]) -> int:
        yaw = int(_down(keys, pybullet.B3G_LEFT_ARROW)) - int(_down(keys, pybullet.B3G_RIGHT_ARROW))
        pitch = int(_down(keys, pybullet.B3G_UP_ARROW)) - int(_down(keys, pybullet.B3G_DOWN_ARROW))
        yaw_code = CODE_YAW_LEFT if yaw > 0 else CODE_YAW_RIGHT if yaw < 0 else CODE_NONE
        pitch_code = CODE_PITCH_UP if pitch > 0 else CODE_PITCH_DOWN if pitch < 0 else CODE_NONE
        if yaw_code and pitch_code:
            code = yaw_code if self._yaw_next else pitch_code
            self._yaw_next = not self._yaw_next
            return code
        return yaw_code or pitch_code

    @staticmethod
    def quit(keys: Mapping[int, int]) -> bool:
        return any(_down(keys, k) for k in QUIT_KEYS)


def record_flight(
    key_events: Iterable[Mapping[int, int]],
    start,
    max_steps: int,
    on_code: Callable[[int], bool] | None = None,
    name: str = "recorded",
) -> LeaderPath:
    """A leader path from a stream of keyboard-event dicts, one per step.

    Args:
      key_events: e.g. a generator calling ``getKeyboardEvents`` each step;
        the flight stops when it ends, a quit key (q, Esc) is pressed, or
        after ``max_steps``.
      start: the leader's start position.
      on_code: called with each step's code (to fly the leader live);
        returning False stops the flight (e.g. the leader crashed).
    """
    leader = KeyboardLeader()
    codes: list[int] = []
    for keys in key_events:
        if len(codes) >= max_steps or KeyboardLeader.quit(keys):
            break
        code = leader.code(keys)
        codes.append(code)
        if on_code is not None and on_code(code) is False:
            break
    return LeaderPath(
        np.asarray(codes, dtype=np.int8), start, name=name, description="recorded with the keyboard in jaxflock record"
    )


class VideoWriter:
    """Frames to a GIF (Pillow), or MP4 when an ffmpeg encoder is installed."""

    def __init__(self, file: str, fps: int = 20):
        self.file = file
        self.fps = fps
        self.frames: list[np.ndarray] = []
        ext = os.path.splitext(file)[1].lower()
        if ext not in (".gif", ".mp4"):
            raise ValueError(f"video file must end in .gif or .mp4, got {file!r}")
        if ext == ".mp4" and not mp4_available():
            raise ValueError("no MP4 encoder found (pip install imageio imageio-ffmpeg); use a .gif file instead")
        self.ext = ext

    def add(self, frame: np.ndarray):
        self.frames.append(np.asarray(frame, dtype=np.uint8))

    def close(self) -> str:
        if not self.frames:
            raise ValueError("no frames to write")
        os.makedirs(os.path.dirname(os.path.abspath(self.file)), exist_ok=True)
        with atomic_path(self.file) as tmp:  # the file is whole or absent
            if self.ext == ".gif":
                from PIL import Image

                images = [Image.fromarray(f).quantize(colors=64, method=Image.Quantize.MEDIANCUT) for f in self.frames]
                images[0].save(
                    tmp, save_all=True, append_images=images[1:], duration=int(1000 / self.fps), loop=0, optimize=True
                )
            else:
                import imageio.v2 as imageio

                with imageio.get_writer(tmp, fps=self.fps) as w:
                    for f in self.frames:
                        w.append_data(f)
        return self.file


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def gui_key_events(bullet, real_time: float | None = None):
    """Keyboard events from the GUI, one dict per step, until the window closes."""
    while bullet.pb.isConnected():
        try:
            keys = bullet.pb.getKeyboardEvents()
        except pybullet.error:
            return
        yield keys
        if real_time:
            time.sleep(real_time)


def has_display() -> bool:
    return display_problem() is None


def display_problem() -> str | None:
    """Why PyBullet's window cannot open here, or None.

    PyBullet's GUI on Linux is an X11 client that ends the whole process with
    "cannot connect to X server" when the display is not there, so the X
    server is asked first (libX11's ``XOpenDisplay``, else a connect to its
    socket)."""
    display = os.environ.get("DISPLAY")
    if not display:
        return "DISPLAY is not set"
    if sys.platform == "darwin":
        return None
    opened = _x_open_display(display)
    if opened is None:
        opened = _x_socket_answers(display)
    return None if opened else f"cannot connect to the X server at DISPLAY={display!r}"


def _x_open_display(display: str) -> bool | None:
    try:
        import ctypes
        import ctypes.util

        name = ctypes.util.find_library("X11")
        if not name:
            return None
        x11 = ctypes.CDLL(name)
    except OSError:
        return None
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = x11.XOpenDisplay(display.encode())
    if not handle:
        return False
    x11.XCloseDisplay(handle)
    return True


def _x_socket_answers(display: str) -> bool:
    import socket

    host, _, rest = display.rpartition(":")
    try:
        number = int(rest.split(".")[0])
    except ValueError:
        return False
    try:
        if host in ("", "unix"):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                sock.settimeout(1.0)
                sock.connect(f"/tmp/.X11-unix/X{number}")
        else:
            socket.create_connection((host, 6000 + number), timeout=1.0).close()
    except OSError:
        return False
    return True
