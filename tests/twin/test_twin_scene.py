"""The scene: two forward-facing arms, a table, three cameras at 224², the robot description."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.twin import scene
from robot_agent.twin.env import TablewareEnv, TwinConfig
from robot_agent.twin.tableware import OBJECTS


def test_scene_has_arms_objects_cameras_and_timing() -> None:
    m = scene.build_model()
    assert m.opt.timestep == scene.PHYSICS_DT == 0.002
    assert [m.camera(i).name for i in range(m.ncam)] == list(scene.CAMERAS)
    for name in OBJECTS:
        assert m.body(name).mass[0] > 0
    assert m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0
    # both arms face +y (forward): their home grasp centres sit in front of their bases
    env = TablewareEnv(TwinConfig(render=False))
    env.reset("ordered", 0)
    for arm, site in env.grasp_sites().items():
        assert site[1] > scene.ARM_BASES[arm][1] + 0.05
    env.close()


def test_robot_spec_is_consistent() -> None:
    spec = scene.robot_spec(scene.build_model())
    assert spec.action_dim == 14 and len(spec.joint_names) == 14
    for a in (spec.lower, spec.upper, spec.home, spec.max_speed):
        assert np.asarray(a).shape == (14,)
    assert (spec.lower <= spec.home).all() and (spec.home <= spec.upper).all()
    assert (spec.max_speed > 0).all()
    assert spec.lower[6] == 0.0 and spec.upper[6] == 1.0  # normalized gripper
    assert spec.control_hz == 20.0 and spec.image_size == 224


def test_three_cameras_render_224() -> None:
    env = TablewareEnv(TwinConfig(render=True))
    obs = env.reset("ordered", 0)
    assert set(obs.images) == set(scene.CAMERAS)
    for img in obs.images.values():
        assert img.shape == (224, 224, 3) and img.dtype == np.uint8
        assert img.std() > 5  # not a blank frame
    assert obs.state.shape == (14,) and obs.state.dtype == np.float32
    assert obs.privileged is not None and {o.name for o in obs.privileged.objects} == set(OBJECTS)
    env.close()


def test_gripper_normalization_round_trip() -> None:
    for g in (0.0, 0.3, 1.0):
        assert abs(scene.finger_to_gripper(scene.gripper_to_finger(g)) - g) < 1e-9
    assert scene.gripper_to_finger(0.0) == scene.FINGER_CLOSED
    assert scene.gripper_to_finger(1.0) == pytest.approx(scene.FINGER_OPEN)
