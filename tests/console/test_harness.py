"""The console tests' own instruments, checked on a plain viser scene: the wire listener, the camera the
page reports, the projection, the pixel checks and the frame counter. If these hold here, a failing
console test is about the console."""

import threading

import numpy as np
import pytest
from console_pixels import (
    canvas_content,
    changed_mask,
    decode_png,
    locate_change,
    overlay_mask,
    projected_box,
)
from console_ui import drag_gizmo

from _browser import PageWatch, measure_frame_rate, wait_for_scene
from _console_listener import ConsoleListener, moved_nodes

viser = pytest.importorskip("viser")


@pytest.fixture
def box_scene():
    """A viser server on a free loopback port with a red box in a movable frame."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    frame = server.scene.add_frame("/mover", position=(0.5, 0.2, 0.0), show_axes=False)
    server.scene.add_box("/mover/box", dimensions=(0.3, 0.3, 0.3), color=(200, 30, 30), position=(0, 0, 0.1))
    yield server, frame
    server.stop()


def _url(server) -> str:
    return f"http://127.0.0.1:{server.get_port()}/"


def test_listener_rebuilds_the_scene_graph_from_the_wire(box_scene):
    server, frame = box_scene
    with ConsoleListener(_url(server), keep_scene=True) as listener:
        frame.position = (0.5, -0.4, 0.0)
        server.flush()
        for _ in range(100):
            if listener.scene.nodes.get("/mover") and listener.scene.nodes["/mover"].position[1] == -0.4:
                break
            threading.Event().wait(0.02)
        points = listener.world_points(["/mover"])
        stats = listener.stats()
    assert listener.error is None
    assert stats.frames >= 1 and stats.by_type.get("BoxMessage") == 1
    # The box's 8 corners, 0.15 m from its centre (0.5, -0.4, 0.1) on every axis.
    np.testing.assert_allclose(points.mean(axis=0), [0.5, -0.4, 0.1], atol=1e-6)
    np.testing.assert_allclose(points.max(axis=0) - points.min(axis=0), [0.3, 0.3, 0.3], atol=1e-6)


def test_about_blank_is_blank_and_a_scene_is_not(page, box_scene):
    page.goto("about:blank")
    assert canvas_content(decode_png(page.screenshot())).is_blank()
    server, _ = box_scene
    page.goto(_url(server))
    wait_for_scene(page)
    page.wait_for_timeout(1500)
    image = decode_png(page.screenshot())
    assert not canvas_content(image, overlay_mask(page, image.shape[:2])).is_blank()


def test_changed_pixels_lie_where_the_moved_node_projects(page, box_scene):
    server, frame = box_scene
    with ConsoleListener(_url(server), keep_scene=True) as listener:
        camera = PageWatch(page)
        page.goto(_url(server))
        wait_for_scene(page)
        page.wait_for_timeout(1500)
        before_image, before = decode_png(page.screenshot()), listener.scene_snapshot()
        box_before = listener.world_points(["/mover"])
        frame.position = (0.5, -0.3, 0.0)
        page.wait_for_timeout(1500)
        counts = measure_frame_rate(page, 0.5)
        after_image, after = decode_png(page.screenshot()), listener.scene_snapshot()
        box_after = listener.world_points(["/mover"])
    assert camera.camera is not None, "the page never reported its camera"
    assert moved_nodes(before, after) == ["/mover", "/mover/box"]
    height, width = before_image.shape[:2]
    pixels, in_front = camera.camera.project(np.concatenate([box_before, box_after]))
    box = projected_box(pixels, in_front, width, height).padded(4, width, height)
    where = locate_change(changed_mask(before_image, after_image), box, overlay_mask(page, (height, width)))
    assert where.inside > 500  # the box left one place and appeared at another: hundreds of pixels
    assert where.inside_share > 0.95
    assert counts.drawn_frames <= counts.animation_frames


def test_dragging_a_gizmo_arm_moves_it_along_that_axis(page):
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        gizmo = server.scene.add_transform_controls("/gizmo", scale=0.3, disable_rotations=True)
        watch = PageWatch(page)
        page.goto(_url(server))
        wait_for_scene(page)
        page.wait_for_timeout(1500)
        drag_gizmo(page, watch, "/gizmo", axis=0, pixels=80)
        page.wait_for_timeout(500)
        moved = np.asarray(gizmo.position)
    finally:
        server.stop()
    assert "TransformControlsUpdateMessage" in watch.sent
    assert moved[0] > 0.05 and abs(moved[1]) < 0.01 and abs(moved[2]) < 0.01, moved
