"""Camera geometry, rendering of known objects, determinism, and the camera sensor in the env."""

from __future__ import annotations

import numpy as np
import pytest

import twin
from twin.camera import PERSON, VEHICLE, Camera, SceneObjects, gsd_m, half_width_m, heading_rad

SC = twin.load_scenario("normal")
POSE_XY = (1000.0, 900.0)  # open ground in the normal map


@pytest.fixture(scope="module")
def camera():
    return Camera(SC.sensor, SC.map)


def quiet(**kw):
    """Sensor config without noise or blur, for pixel-exact checks."""
    over = {"sensor.noise_std": 0.0, "sensor.exposure_s": 0.0, **{f"sensor.{k}": v for k, v in kw.items()}}
    return twin.apply_overrides(SC, **over).sensor


def render_one(cam, pose, objs, vis=1e9, seed=0, speed=0.0, jam=0.0):
    return cam.render(np.array([pose]), np.array([speed]), np.array([vis]), np.array([0.0]), np.array([jam]),
                      objs, np.random.default_rng(seed))


def test_footprint_and_gsd_match_hand_computed_values():
    # 70 deg square FOV, 128 px: half width = agl * tan(35 deg) = 0.700208 * agl
    assert half_width_m(100.0, 70.0) == pytest.approx(70.0208, abs=1e-3)
    assert gsd_m(100.0, 70.0, 128) == pytest.approx(140.0415 / 128, abs=1e-5)  # 1.09407 m/px
    assert gsd_m(30.0, 70.0, 128) == pytest.approx(0.328222, abs=1e-5)
    assert gsd_m(150.0, 70.0, 128) == pytest.approx(1.641111, abs=1e-5)
    # the sensing grid uses the same footprint
    from twin.sensing import Coverage
    from twin.terrain import build_map

    cov = Coverage(SC, build_map(SC.map))
    assert cov.half_width_m(np.array([100.0]))[0] == pytest.approx(70.0208, abs=1e-3)


def test_world_pixel_projection_follows_heading(camera):
    g = gsd_m(80.0, 70.0, 128)
    c = 63.5
    north_up = np.array([[*POSE_XY, 80.0, 0.0]])
    pts = np.array([[POSE_XY[0], POSE_XY[1] + 10.0], [POSE_XY[0] + 10.0, POSE_XY[1]]])
    uv = camera.world_to_pixel(north_up, pts)[0]
    np.testing.assert_allclose(uv[0], [c, c - 10.0 / g], atol=1e-9)  # north is up
    np.testing.assert_allclose(uv[1], [c + 10.0 / g, c], atol=1e-9)  # east is right
    east = np.array([[*POSE_XY, 80.0, np.pi / 2]])  # flying east: east is up, south is right
    uv = camera.world_to_pixel(east, np.array([[POSE_XY[0] + 10.0, POSE_XY[1]], [POSE_XY[0], POSE_XY[1] - 10.0]]))[0]
    np.testing.assert_allclose(uv, [[c, c - 10.0 / g], [c + 10.0 / g, c]], atol=1e-9)
    back = camera.pixel_to_world(np.repeat(east, 2, 0), uv)
    np.testing.assert_allclose(back, [[POSE_XY[0] + 10.0, POSE_XY[1]], [POSE_XY[0], POSE_XY[1] - 10.0]], atol=1e-9)
    np.testing.assert_allclose(heading_rad(np.array([[5.0, 0.0], [0.0, -3.0], [0.1, 0.1]])), [np.pi / 2, np.pi, 0.0])


def test_known_object_appears_at_expected_pixel():
    cam = Camera(quiet(), SC.map)
    pose = np.array([*POSE_XY, 60.0, 0.7])
    target_uv = np.array([[40.0, 90.0]])
    xy = cam.pixel_to_world(pose[None], target_uv)
    objs = SceneObjects(xy, np.array([VEHICLE]), np.array([0.3]), np.array([40.0]))
    fr = render_one(cam, pose, objs)
    diff = fr.images[0].astype(float) - fr.prior[0]
    empty = render_one(cam, pose, SceneObjects.empty())
    base = empty.images[0].astype(float) - empty.prior[0]  # clutter the prior does not know
    obj = np.clip(diff - base, 0, None)
    vv, uu = np.mgrid[0:128, 0:128]
    centroid = np.array([(obj * uu).sum(), (obj * vv).sum()]) / obj.sum()
    np.testing.assert_allclose(centroid, target_uv[0], atol=0.35)
    assert np.unravel_index(obj.argmax(), obj.shape) in {(90, 40), (89, 40), (90, 39), (91, 40), (90, 41)}


def test_object_energy_is_conserved_and_peak_falls_with_altitude():
    cam = Camera(quiet(), SC.map)
    xy = np.array([POSE_XY])
    peaks, energies, expected = [], [], []
    # contrast per altitude: below saturation at 30 m, and bright enough higher up that
    # rounding to uint8 loses < 2 % of the energy
    for agl, contrast in ((30.0, 200.0), (80.0, 1000.0), (150.0, 1000.0)):
        objs = SceneObjects(xy, np.array([PERSON]), np.array([0.0]), np.array([contrast]))
        pose = np.array([POSE_XY[0] + 0.3, POSE_XY[1] - 0.2, agl, 0.0])
        a = render_one(cam, pose, objs).images[0].astype(float)
        b = render_one(cam, pose, SceneObjects.empty()).images[0].astype(float)
        d = a - b
        g = gsd_m(agl, 70.0, 128)
        energies.append(d.sum() * g * g)
        expected.append(contrast * np.pi * 0.25 * 0.15)  # contrast x area (grey level m^2)
        peaks.append(d.max() / contrast)
    np.testing.assert_allclose(energies, expected, rtol=0.03)
    assert peaks[0] > 2 * peaks[1] > 0 and peaks[1] > 2 * peaks[2] > 0


def test_fog_lowers_contrast_and_jamming_drops_frames():
    cam = Camera(quiet(jam_drop_factor=1.0), SC.map)
    pose = np.array([*POSE_XY, 100.0, 0.0])
    objs = SceneObjects(np.array([POSE_XY]), np.array([VEHICLE]), np.array([0.0]), np.array([40.0]))
    clear = render_one(cam, pose, objs).images[0].astype(float)
    fog = render_one(cam, pose, objs, vis=500.0).images[0].astype(float)
    assert fog.std() < 0.6 * clear.std()
    assert (fog.max() - np.median(fog)) < 0.6 * (clear.max() - np.median(clear))
    jammed = render_one(cam, pose, objs, jam=1.0)
    assert not jammed.valid[0] and jammed.images[0].max() == 0


def test_rendering_is_deterministic_for_a_seed(camera):
    poses = np.array([[*POSE_XY, 70.0, 0.4], [3000.0, 600.0, 120.0, -2.0]])
    objs = SceneObjects(np.array([POSE_XY, [3010.0, 610.0]]), np.array([PERSON, VEHICLE]), np.zeros(2),
                        np.array([300.0, 40.0]))
    args = (poses, np.array([10.0, 20.0]), np.array([800.0, 1e4]), np.array([5.0, 0.0]), np.array([0.0, 0.5]), objs)
    a = camera.render(*args, np.random.default_rng(7))
    b = camera.render(*args, np.random.default_rng(7))
    c = camera.render(*args, np.random.default_rng(8))
    np.testing.assert_array_equal(a.images, b.images)
    assert not np.array_equal(a.images, c.images)


def _scan_actions(env, k):
    rng = np.random.default_rng(k)
    return {a: np.array([*rng.uniform(-1, 1, 2), 0.0, 1.0 if i % 2 == 0 else -1.0, 1.0], np.float32)
            for i, a in enumerate(env.agents)}


def _camera_env(**kw):
    return twin.make_env("adversarial", n_drones=4, max_steps=30, **{"sensor.kind": "camera", **kw})


def test_camera_sensor_env_renders_only_scanning_drones_and_is_deterministic():
    logs = []
    for _ in range(2):
        env = _camera_env(**{"decoys.count": 200})
        env.reset(seed=3)
        log = []
        for k in range(30):
            env.step(_scan_actions(env, k))
            w = env.world
            np.testing.assert_array_equal(w.sensor.frame_drones, np.nonzero(w.scanning)[0])
            log.append(w.sensor.frames.images.sum() if w.sensor.frames is not None else -1)
            log.append(w.alerts_xy.round(6).tobytes())
        logs.append(log)
    assert logs[0] == logs[1]
    assert set(env.world.sensor.frame_drones.tolist()) <= {0, 2}


def test_pixel_observations():
    env = _camera_env(**{"sensor.obs_mode": "pixels"})
    space = env.observation_space("drone_0")
    assert set(space.spaces) == {"vector", "pixels"} and space["pixels"].shape == (128, 128)
    obs, _ = env.reset(seed=1)
    assert obs["drone_0"]["pixels"].max() == 0 and space.contains(obs["drone_0"])
    obs, *_ = env.step(_scan_actions(env, 0))
    assert obs["drone_0"]["pixels"].max() > 0  # scanned this step
    assert obs["drone_1"]["pixels"].max() == 0  # never scanned
    with pytest.raises(twin.ScenarioError, match="pixels"):
        twin.make_env("normal", n_drones=2, **{"sensor.kind": "analytic", "sensor.obs_mode": "pixels"})
    vector = twin.make_env("normal", n_drones=2)
    assert vector.observation_space("drone_0").shape == (vector.obs_dim,)
