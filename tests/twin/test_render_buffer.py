"""SceneRenderer's offscreen buffer at the renderer's own size (not the model's 1280×960): the same pixels,
bit for bit, as a context with the model's full buffer; the model's size fields are left as they were."""

import mujoco
import numpy as np

from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.render import SceneRenderer
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject


def _frames(renderer, data):
    full = renderer.render(data, "d415", segmentation=True)
    window = renderer.render_segmentation_window(data, "d415", (40, 30, 200, 150))
    return full.rgb, full.depth, full.segmentation, *window


def test_a_buffer_of_the_renders_size_renders_the_full_buffers_pixels():
    box = SceneObject(shape="box", size_m=(0.04, 0.04, 0.04), pos_m=(0.09, -0.05, 0.02))
    world = PhysicalWorld(SceneConfig(objects=(box,)))
    model = world.model
    full_size = (model.vis.global_.offwidth, model.vis.global_.offheight)
    for width, height in ((640, 480), (320, 240)):
        fitted = SceneRenderer(model, width, height)
        reference = SceneRenderer(model, width, height)
        try:
            assert (model.vis.global_.offwidth, model.vis.global_.offheight) == full_size
            assert (fitted._context.offWidth, fitted._context.offHeight) == (width, height)
            reference._gl.make_current()
            reference._context.free()
            reference._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, reference._context)
            reference._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
            assert (reference._context.offWidth, reference._context.offHeight) == full_size
            for got, want in zip(_frames(fitted, world.data), _frames(reference, world.data), strict=True):
                np.testing.assert_array_equal(got, want)
        finally:
            fitted.close()
            reference.close()


def test_a_renderer_made_while_another_thread_makes_one_waits_and_sees_the_models_own_size():
    import threading

    from dualtwin.twin import render

    world = PhysicalWorld(SceneConfig())
    visual = world.model.vis.global_
    full_size = (visual.offwidth, visual.offheight)
    made, errors = [], []

    def make():
        try:
            made.append(SceneRenderer(world.model, 640, 480))
        except Exception as exc:  # noqa: BLE001 - the test reports whatever it was
            errors.append(exc)

    with render._BUFFER_SIZE_LOCK:  # as another thread's renderer does while it makes its context
        visual.offwidth, visual.offheight = 320, 240
        thread = threading.Thread(target=make)
        thread.start()
        thread.join(timeout=0.2)
        assert thread.is_alive()  # it cannot pass the lock: it waits
        visual.offwidth, visual.offheight = full_size
    thread.join()
    assert errors == [] and len(made) == 1
    made[0].close()
