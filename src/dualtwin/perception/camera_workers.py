"""One thread per camera for DT2's render and the detector of that camera, side by side with the others'.

With two D415s, each frame is two renders of DT2 and two detections. One after the other they cost the sum
of both on a machine with two cores; in threads they overlap: MuJoCo's renderer releases the GIL while it
draws and reads back, OpenCV and the numba kernels (perception/pixel_kernels.py, ssim_kernels.py,
twin/render_kernels.py, all `nogil`) release it in their loops. A GL context is current in one thread at
a time, so each camera's thread renders with `TwinViewRenderers` of its own (perception/twin_view.py),
made in that thread on its first render, and synced to DT2's state before each job: the images are DT2's
own, bit for bit. A thread of its own per camera (a one-worker pool each) keeps every context in the
thread that made it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor, wait

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.perception.twin_view import TwinViewRenderers
from dualtwin.twin.twin import DigitalTwin


class CameraWorkers:
    """A thread per camera, each with DT2's renderers of its own (`renderers[camera]`)."""

    def __init__(self, twin: DigitalTwin, cameras: Iterable[str], thread_name: str = "dualtwin-camera"):
        names = list(cameras)
        if not names or len(set(names)) != len(names):
            raise ConfigError(f"CameraWorkers needs distinct camera names, got {names}")
        self.twin = twin
        self.renderers = {name: TwinViewRenderers(twin) for name in names}
        self._executors = {name: ThreadPoolExecutor(1, f"{thread_name}-{name}") for name in names}
        self._last: dict[str, Future] = {}  # each camera's last job

    def submit(self, camera: str, job: Callable, *args) -> Future:
        """Run job(*args, renderers) in the camera's thread with its renderers, synced to DT2 as it is now.

        DT2's joints may be synced to the next frame once this returns (the renderers read their own copy
        of DT2's state); its model and what is placed in it must stay until the job is done.
        """
        if camera not in self._executors:
            raise ConfigError(f"no worker for camera {camera!r}; these have {list(self._executors)}")
        renderers = self.renderers[camera]
        last = self._last.get(camera)
        if last is not None:
            wait([last])  # a job its caller left (an error meanwhile) may still read the state copy
        renderers.sync()
        self._last[camera] = self._executors[camera].submit(job, *args, renderers)
        return self._last[camera]

    def close(self) -> None:
        """Free each thread's GL contexts in that thread, then end the threads; safe to call twice."""
        for name, executor in self._executors.items():
            executor.submit(self.renderers[name].close).result()
            executor.shutdown()
        self._executors.clear()


class WindowPassThread:
    """DT2's full-size segmentation window pass (`render_segmentation_window`) in a thread of its own.

    `render_twin_view` with it starts the window pass here, renders the small colour and depth in the
    caller's thread meanwhile, then waits for the window (perception/twin_view.py). A `CameraWorkers` of
    one worker: its renderers, made and freed in its thread, synced to DT2 at `submit`. Use it from one
    caller thread, for DT2's own renders (not for a camera's worker thread, whose renderers hold a state
    of their own).
    """

    def __init__(self, twin: DigitalTwin, thread_name: str = "dualtwin-window"):
        self.twin = twin
        self._workers: CameraWorkers | None = CameraWorkers(twin, ["window"], thread_name)

    def submit(self, camera: str, window_px: tuple[int, int, int, int], width: int, height: int) -> Future:
        """Start the window pass of DT2 as it is now; the future's result is (segmentation, depth)."""
        if self._workers is None:
            raise DeviceError("WindowPassThread used after close()")
        return self._workers.submit("window", _window_pass, camera, window_px, width, height)

    def close(self) -> None:
        """Free the thread's GL contexts in that thread, then end it; safe to call twice."""
        if self._workers is not None:
            self._workers.close()
            self._workers = None


def _window_pass(camera: str, window_px, width: int, height: int, renderers: TwinViewRenderers):
    return renderers.render_segmentation_window(camera, window_px, width, height)
