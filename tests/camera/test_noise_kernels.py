"""camera/noise_kernels.py: the simulated D415's colour, depth and edge steps bit for bit the OpenCV and
numpy chains they replaced (kept here as the reference), on random images and on the camera's frames."""

import cv2
import numpy as np
import pytest

from dualtwin.camera import SimulatedD415, SimulatedD415Config
from dualtwin.camera.noise_kernels import depth_jumps, noisy_colour, noisy_depth
from dualtwin.camera.simulated import NOISE_POOL_SIZE, _colour_lut, edge_mask, noise_pool
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_file import load_scene_file

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _chain_edge_mask(depth_m, jump_m, band_px):
    if band_px == 0:
        return np.zeros(depth_m.shape, bool)
    z = np.where(depth_m > 0, depth_m, np.inf).astype(np.float32)
    with np.errstate(invalid="ignore"):
        mask = (cv2.dilate(z, _CROSS) - z) > jump_m
        mask |= (z - cv2.erode(z, _CROSS)) > jump_m
    if band_px > 1:
        size = 2 * band_px - 1
        mask = cv2.dilate(mask.view(np.uint8), np.ones((size, size), np.uint8)).view(bool)
    return mask


def _chain_colour(rgb, lut, window, sigma):
    x = cv2.LUT(rgb, lut)
    if sigma > 0:
        x = cv2.scaleAdd(window, sigma, x)
    return cv2.convertScaleAbs(cv2.max(x, 0.0))


def _chain_depth(true_depth, scaled_depth, window, always_invalid, c: SimulatedD415Config):
    if c.subpixel_px > 0:
        denominator = cv2.multiply(scaled_depth, window)
        denominator += np.float32(1.0)
        depth = cv2.divide(true_depth, denominator)
        invalid = denominator <= 0
    else:
        depth = true_depth.copy()
        invalid = np.zeros(true_depth.shape, bool)
    if c.depth_unit_m > 0:
        depth *= np.float32(1.0 / c.depth_unit_m)
        np.rint(depth, out=depth)
        depth *= np.float32(c.depth_unit_m)
    invalid |= always_invalid
    invalid |= depth < np.float32(c.min_range_m)
    invalid |= depth > np.float32(c.max_range_m)
    np.copyto(depth, np.float32(0.0), where=invalid)
    return depth


def _kernel_colour(rgb, lut, pool, offset, sigma):
    out = np.empty(rgb.shape, np.uint8)
    noisy_colour(rgb, lut[0], pool, offset, np.float32(sigma), out)
    return out


def _kernel_depth(true_depth, scaled_depth, pool, offset, always_invalid, c: SimulatedD415Config):
    out = np.empty(true_depth.shape, np.float32)
    per_unit = np.float32(1.0 / c.depth_unit_m) if c.depth_unit_m > 0 else np.float32(0.0)
    noisy_depth(
        true_depth,
        scaled_depth,
        pool,
        offset,
        c.subpixel_px > 0,
        always_invalid,
        per_unit,
        np.float32(c.depth_unit_m),
        np.float32(c.min_range_m),
        np.float32(c.max_range_m),
        out,
    )
    return out


def _random_depth(seed, shape=(60, 80)):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.1, 3.0, shape).astype(np.float32)
    depth[rng.random(shape) < 0.1] = 0.0  # holes: nothing hit
    depth[20:30, 30:50] += 0.1
    return depth


@pytest.mark.parametrize("band_px", [0, 1, 2, 3])
def test_the_edge_mask_is_the_dilate_erode_chain(band_px):
    for seed in range(3):
        depth = _random_depth(seed)
        for jump_m in (0.02, 0.04, 0.3):
            np.testing.assert_array_equal(
                edge_mask(depth, jump_m, band_px), _chain_edge_mask(depth, jump_m, band_px)
            )
    holes = np.empty(depth.shape, bool)
    depth_jumps(depth, np.float32(0.04), True, holes)  # the camera's band 1: jumps and holes in one pass
    np.testing.assert_array_equal(holes, _chain_edge_mask(depth, np.float32(0.04), 1) | (depth <= 0))


@pytest.mark.parametrize("sigma", [0.0, 2.0, 1.7, 7.3])
def test_the_colour_is_the_lookup_scale_add_and_round_chain(sigma):
    config = SimulatedD415Config(colour_noise_sigma=sigma, colour_gamma=1.13, colour_gain=(1.2, 0.9, 1.0))
    lut = _colour_lut(config)
    pool = noise_pool(2, 3 * 120 * 160)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (120, 160, 3)).astype(np.uint8)
    rgb[:4] = 255  # saturation, and the bottom of the scale
    rgb[4:8] = 0
    for offset in (0, 12_345, NOISE_POOL_SIZE - 7):
        window = pool[offset : offset + rgb.size].reshape(rgb.shape)
        np.testing.assert_array_equal(
            _kernel_colour(rgb, lut, pool, offset, sigma), _chain_colour(rgb, lut, window, sigma)
        )


@pytest.mark.parametrize(
    "changes", [{}, {"subpixel_px": 0.0}, {"depth_unit_m": 0.0}, {"subpixel_px": 0.9, "min_range_m": 0.5}]
)
def test_the_depth_is_the_multiply_divide_quantise_and_invalidate_chain(changes):
    config = SimulatedD415Config(**changes)
    pool = noise_pool(3, 120 * 160)
    rng = np.random.default_rng(4)
    ramp = np.linspace(0.1, 3.0, 160, dtype=np.float32)  # below the minimum range, and far
    true_depth = np.tile(ramp, (120, 1)) + rng.normal(0, 0.001, (120, 160)).astype(np.float32)
    true_depth[rng.random(true_depth.shape) < 0.05] = 0.0
    true_depth[:3] = 30.0  # far: the noise pushes some disparities through zero
    per_m = np.float32(config.subpixel_px / (600.0 * config.baseline_m))
    scaled = true_depth * np.float32(per_m * 40)  # strong noise: every branch
    always = (true_depth <= 0) | (rng.random(true_depth.shape) < 0.05)
    for offset in (0, 777, NOISE_POOL_SIZE - 3):
        window = pool[offset : offset + true_depth.size].reshape(true_depth.shape)
        want = _chain_depth(true_depth, scaled, window, always, config)
        got = _kernel_depth(true_depth, scaled, pool, offset, always, config)
        np.testing.assert_array_equal(got, want)
        assert (want == 0).any() and (want > 0).any()


def test_the_cameras_frames_are_the_chains_frames_as_the_robot_moves():
    scene = load_scene_file("examples/scenes/foreign_objects.toml")
    world = PhysicalWorld(scene)
    with SimulatedUR3(world=world) as robot, SimulatedD415(world) as camera:
        home = robot.read_joints().position_rad.copy()
        config = camera.config
        for k in range(4):
            robot.servo(home + 0.1 * k * np.eye(6)[0], 1 / 30)
            frame = camera.read()
            clean = camera._clean
            offsets = np.random.default_rng((config.seed, frame.frame_id)).integers(0, NOISE_POOL_SIZE, 2)
            pool = camera._pool
            rgb_window = pool[offsets[0] : offsets[0] + clean.rgb.size].reshape(clean.rgb.shape)
            depth_window = pool[offsets[1] : offsets[1] + clean.depth_m.size].reshape(clean.depth_m.shape)
            always = _chain_edge_mask(clean.depth_m, config.edge_jump_m, config.edge_band_px)
            always |= clean.depth_m <= 0
            np.testing.assert_array_equal(clean.always_invalid, always)
            want_rgb = _chain_colour(clean.rgb, _colour_lut(config), rgb_window, config.colour_noise_sigma)
            np.testing.assert_array_equal(frame.rgb, want_rgb)
            want = _chain_depth(clean.depth_m, clean.scaled_depth, depth_window, always, config)
            np.testing.assert_array_equal(frame.depth_m, want)
