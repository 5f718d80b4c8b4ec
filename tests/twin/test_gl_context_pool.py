"""A closed renderer's GL context serves the next renderer: the same pixels, bit for bit, as a fresh context;
any thread may take it; the pool is bounded, a forked child never uses it, and the exit is quiet."""

import os
import subprocess
import sys
import threading

import numpy as np

from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin import gl_context_pool
from dualtwin.twin.render import SceneRenderer
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject


def _world(*objects):
    return PhysicalWorld(SceneConfig(objects=objects))


def _frames(renderer, world):
    full = renderer.render(world.data, "d415", segmentation=True)
    window = renderer.render_segmentation_window(world.data, "d415", (40, 30, 200, 150))
    return full.rgb, full.depth, full.segmentation, *window


def test_a_reused_context_renders_a_fresh_contexts_pixels_after_another_model_and_size():
    box = _world(SceneObject(shape="box", size_m=(0.04, 0.04, 0.04), pos_m=(0.09, -0.05, 0.02)))
    cylinder = _world(SceneObject(shape="cylinder", size_m=(0.02, 0.05), pos_m=(-0.06, 0.04, 0.05)))
    gl_context_pool.free_idle()
    with SceneRenderer(box.model, 640, 480) as fresh:  # the pool is empty: a context of its own
        want = _frames(fresh, box)
        first_context = fresh._gl
    with SceneRenderer(cylinder.model, 320, 240) as other:  # another model, size and segmentation pass
        assert other._gl is first_context
        other.render(cylinder.data, "d415", segmentation=True, segmentation_scale=4)
    with SceneRenderer(box.model, 640, 480) as reused:
        assert reused._gl is first_context
        got = _frames(reused, box)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert gl_context_pool.idle_count() == 1


def test_a_context_released_by_a_thread_renders_in_another():
    world = _world()
    gl_context_pool.free_idle()
    made = []

    def render_and_close():
        with SceneRenderer(world.model, 320, 240) as renderer:
            made.append((renderer._gl, renderer.render(world.data, "d415").rgb))

    thread = threading.Thread(target=render_and_close)
    thread.start()
    thread.join()
    thread_context, thread_rgb = made[0]
    assert gl_context_pool.idle_count() == 1
    with SceneRenderer(world.model, 320, 240) as renderer:  # made current here: the thread let it go
        assert renderer._gl is thread_context
        np.testing.assert_array_equal(renderer.render(world.data, "d415").rgb, thread_rgb)


def test_a_renderer_closed_by_another_thread_than_its_own_frees_its_context():
    world = _world()
    gl_context_pool.free_idle()
    made = []
    thread = threading.Thread(target=lambda: made.append(SceneRenderer(world.model, 320, 240)))
    thread.start()
    thread.join()
    renderer = made[0]
    context = renderer._gl
    renderer.close()  # still current in the thread that made it: it cannot be handed on
    assert gl_context_pool.idle_count() == 0
    assert context._context is None  # freed


def test_the_pool_keeps_at_most_max_idle_contexts():
    world = _world()
    gl_context_pool.free_idle()
    renderers = [SceneRenderer(world.model, 160, 120) for _ in range(gl_context_pool.MAX_IDLE + 2)]
    contexts = [r._gl for r in renderers]
    assert len({id(c) for c in contexts}) == len(contexts)
    for renderer in renderers:
        renderer.close()
    assert gl_context_pool.idle_count() == gl_context_pool.MAX_IDLE
    assert [c._context is None for c in contexts] == [True, True] + [False] * gl_context_pool.MAX_IDLE
    gl_context_pool.free_idle()
    assert gl_context_pool.idle_count() == 0
    assert all(c._context is None for c in contexts)


def test_a_forked_child_starts_with_an_empty_pool_and_leaves_the_parents_contexts_alone():
    world = _world()
    with SceneRenderer(world.model, 160, 120) as renderer:
        context = renderer._gl
    assert gl_context_pool.idle_count() >= 1
    pid = os.fork()
    if pid == 0:  # the child: exit at once, with what it saw as its status
        os._exit(10 + gl_context_pool.idle_count())
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 10
    with SceneRenderer(world.model, 160, 120) as again:  # the parent's context still works
        assert again._gl is context
        assert again.render(world.data, "d415").rgb.any()


def test_a_process_that_exits_with_idle_contexts_prints_nothing():
    script = (
        "from dualtwin.sim.world import PhysicalWorld\n"
        "from dualtwin.twin.render import SceneRenderer\n"
        "from dualtwin.twin.scene_config import SceneConfig\n"
        "world = PhysicalWorld(SceneConfig())\n"
        "for size in ((320, 240), (640, 480), (320, 240)):\n"
        "    with SceneRenderer(world.model, *size) as r:\n"
        "        r.render(world.data, 'd415')\n"
        "kept = SceneRenderer(world.model, 160, 120)\n"  # one left open at the exit as well
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert (result.returncode, result.stdout, result.stderr) == (0, "", "")
