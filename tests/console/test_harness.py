"""The console tests' own instruments, checked on a plain viser scene: the wire listener, the camera the
page reports, the projection, the pixel checks and the frame counter. If these hold here, a failing
console test is about the console."""

import threading
import time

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

from _browser import CanvasBox, PageCamera, PageWatch, measure_frame_rate, wait_for_scene
from _console_listener import ConsoleListener, moved_nodes
from dualtwin.console.access import opening_timeout

viser = pytest.importorskip("viser")

# For a page's first drawn frame in software WebGL on a loaded machine, a bound only a stuck page reaches:
# on the 2-vCPU AMD VM the test took 16.7 s beside make test's two other workers, and over 20 s beside three.
DRAWN_TIMEOUT_S = 60.0


def _viser_server():
    """A plain viser server on a free loopback port that drops a connection sending nothing after 3 s, as
    the console's does (console/access.py): stopping it waits for no browser's spare connection (6 s)."""
    with opening_timeout():
        return viser.ViserServer(host="127.0.0.1", port=0, verbose=False)


@pytest.fixture
def box_scene():
    """A viser server on a free loopback port with a red box in a movable frame."""
    server = _viser_server()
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
    # The first drawn frame comes when software WebGL gets to it: poll, not a fixed wait (1.5 s was too
    # short at load 27).
    deadline = time.monotonic() + DRAWN_TIMEOUT_S
    while True:
        image = decode_png(page.screenshot())
        drawn = not canvas_content(image, overlay_mask(page, image.shape[:2])).is_blank()
        if drawn or time.monotonic() > deadline:
            break
        page.wait_for_timeout(250)
    assert drawn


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
        placed = camera.screen_camera(page)
    assert moved_nodes(before, after) == ["/mover", "/mover/box"]
    height, width = before_image.shape[:2]
    pixels, in_front = placed.project(np.concatenate([box_before, box_after]))
    box = projected_box(pixels, in_front, width, height).padded(4, width, height)
    where = locate_change(changed_mask(before_image, after_image), box, overlay_mask(page, (height, width)))
    assert where.inside > 500  # the box left one place and appeared at another: hundreds of pixels
    assert where.inside_share > 0.95
    assert counts.drawn_frames <= counts.animation_frames


def test_a_camera_report_projects_onto_the_page_whatever_the_pixel_ratio():
    # The same view rendered at pixel ratio 1 and at viser's adaptive 0.75 (a slow page): the reports'
    # images differ (1280×800, 960×600), the page's pixels do not. The eye at 1 m on -z looks along +z
    # (OpenCV: x right, y down); a point 0.1 m right and 0.05 m down of the axis, 1 m ahead.
    canvas = CanvasBox(left=0.0, top=0.0, width=1280.0, height=800.0)
    view = {"wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, -1.0), "fov_rad": 2 * np.arctan(0.5)}
    full = PageCamera(**view, width_px=1280, height_px=800).on(canvas)
    reduced = PageCamera(**view, width_px=960, height_px=600).on(canvas)
    point = np.array([[0.1, 0.05, 0.0]])
    # focal = (800 / 2) / tan(fov / 2) = 800 px: the point is 80 px right and 40 px below the centre.
    np.testing.assert_allclose(full.project(point)[0], [[720.0, 440.0]])
    np.testing.assert_allclose(reduced.project(point)[0], [[720.0, 440.0]])
    with pytest.raises(AssertionError, match="placed on its canvas"):
        PageCamera(**view, width_px=960, height_px=600).project(point)


# fixedDpr: viser's query parameter that pins the page's pixel ratio; 0.75 is where its adaptive DPR puts
# a page that draws at a frame or two a second, the console's on software WebGL.
@pytest.mark.parametrize("query", ["", "?fixedDpr=0.75"], ids=["pixel-ratio-1", "pixel-ratio-0.75"])
def test_dragging_a_gizmo_arm_moves_it_along_that_axis(page, query):
    # (At ratio 1 viser's adaptive DPR may still lower it: only the pinned ratio's image size is checked.)
    server = _viser_server()
    try:
        gizmo = server.scene.add_transform_controls("/gizmo", scale=0.3, disable_rotations=True)
        watch = PageWatch(page)
        page.goto(_url(server) + query)
        wait_for_scene(page)
        page.wait_for_timeout(1500)
        drag_gizmo(page, watch, "/gizmo", axis=0, pixels=80)
        page.wait_for_timeout(500)
        moved = np.asarray(gizmo.position)
        reported = watch.camera
    finally:
        server.stop()
    if query:
        assert (reported.width_px, reported.height_px) == (960, 600), "the page did not render at 0.75"
    assert "TransformControlsUpdateMessage" in watch.sent
    assert moved[0] > 0.05 and abs(moved[1]) < 0.01 and abs(moved[2]) < 0.01, moved
