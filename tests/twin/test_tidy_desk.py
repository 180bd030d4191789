"""Tidy up the desk: the scene (bag, bottles, tissue in the ALOHA cell), its layouts, its physics and its checks.

The bag is opened, and the bottle and tissue picked, by the scripted motions of ``tidy_expert`` on the real arms
(the expert's subtask planner does not exist yet); every grasp holds by friction.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from robot_agent.twin import kinematics, rotations, scene, tidy_desk, tidy_expert, tidy_layouts, tidy_task
from robot_agent.twin.reach import Reacher
from robot_agent.twin.tidy_env import TidyDeskEnv, TidyEnvConfig
from robot_agent.twin.tidy_task import DeskState


@pytest.fixture(scope="module")
def reach() -> Reacher:
    return Reacher()


@pytest.fixture(scope="module")
def env() -> TidyDeskEnv:
    e = TidyDeskEnv(TidyEnvConfig(render=False))
    yield e
    e.close()


def _settle(env: TidyDeskEnv, seconds: float) -> None:
    for _ in range(int(round(seconds * scene.CONTROL_HZ))):
        env.step(env.spec.home)


def _inflate(env: TidyDeskEnv, height: float) -> None:
    """Raise the bag's top layer into a dome ``height`` high (an opened bag), by moving its vertices."""
    mesh, c = env.mesh, env.config.desk.bag
    top = np.setdiff1d(mesh.top.ravel(), mesh.bottom.ravel())
    p = mesh.points[top]
    bag = env.bag_vertices()
    bag[top, 2] += height * np.cos(math.pi * p[:, 0] / c.width) * np.sin(0.5 * math.pi * p[:, 1] / c.length)
    env.set_bag_vertices(bag)


# ---- the scene -------------------------------------------------------------------------------------------------
def test_scene_is_the_aloha_cell_with_a_flex_bag_bottles_and_a_soft_tissue(env: TidyDeskEnv) -> None:
    m = env.model
    assert [m.camera(i).name for i in range(m.ncam)] == list(scene.CAMERAS)
    assert env.spec.action_dim == 14 and env.spec.image_size == 224
    assert m.nflex == 2 and m.flex_dim[env.bag_flex] == 2 and m.flex_dim[env.tissue_flex] == 3
    # every bag vertex can touch the desk at once: within MuJoCo's 50 contacts per (flex, geom) pair
    assert m.flex_vertnum[env.bag_flex] <= 50
    assert m.flex_nodenum[env.tissue_flex] == 8  # trilinear: eight nodes, 24 dofs
    for name in tidy_desk.BOTTLES:
        assert m.body(name).mass[0] > 0
        assert m.geom(f"{name}/body").rgba[3] < 0.5  # clear plastic
    assert m.nbody > 0 and m.neq == 0  # no welds or other equality constraints anywhere


def test_layouts_are_seeded_and_keep_the_bottles_on_either_side() -> None:
    for scenario in tidy_layouts.SCENARIOS:
        a, b = tidy_layouts.generate(scenario, 3), tidy_layouts.generate(scenario, 3)
        assert a == b
        xs = sorted(x for x, _, _ in a.bottles.values())
        assert xs[0] < a.bag[0] - 0.15 and xs[1] > a.bag[0] + 0.15
    assert tidy_layouts.generate("flat", 1) != tidy_layouts.generate("flat", 2)
    with pytest.raises(ValueError):
        tidy_layouts.generate("ordered", 0)
    with pytest.raises(ValueError):
        tidy_layouts.generate("flat", -1)


@pytest.mark.parametrize("scenario", tidy_layouts.SCENARIOS)
def test_each_layout_settles_on_the_desk_with_the_mouth_shut(env: TidyDeskEnv, scenario: str) -> None:
    env.reset(scenario, 0)
    s = env.desk_state()
    assert s.bag[:, 2].min() > 0.0  # on the desk, not sunk into it
    # at rest: nothing moves more than a few millimetres in the next half second
    _settle(env, 0.5)
    assert np.abs(env.bag_vertices() - s.bag).max() < 0.005
    assert not tidy_task.mouth_open(s.bag, env.mesh)
    assert not any(tidy_task.goal_checks(s, env.mesh).values())
    height = s.bag[:, 2].max()
    if scenario == "flat":  # flat but for a mouth corner that curls up a couple of centimetres
        assert height < 0.035
    else:  # wrinkled, or folded with the flap over the bag and the crease standing up (see the twin README)
        assert 0.02 < height < 0.15


# ---- physics ---------------------------------------------------------------------------------------------------
def test_bag_opens_under_the_scripted_pinch_and_stays_open_while_held(env: TidyDeskEnv, reach: Reacher) -> None:
    env.reset("flat", 0)
    acts = tidy_expert.open_bag(reach, env.state(), env.bag_vertices(), env.mesh, env.layout.bag[2])
    for a in acts:
        env.step(a)
    for a in [acts[-1]] * 20:  # hold for 1 s
        env.step(a)
    s = env.desk_state()
    assert tidy_task.mouth_open(s.bag, env.mesh)
    assert s.bag[env.mesh.mouth_bottom[1:-1], 2].max() < 0.03  # the bottom layer stayed on the desk
    edge = s.bag[env.mesh.mouth_top[len(env.mesh.mouth_top) // 2]]
    assert np.linalg.norm(edge - env.data.site("left_grasp").xpos) < 0.04  # the pinch holds the film
    # let go: the bag falls shut
    release = reach.grip(acts[-1], "left", 1.0, 6)
    for a in release + [release[-1]] * 14:
        env.step(a)
    assert not tidy_task.mouth_open(env.desk_state().bag, env.mesh)


@pytest.mark.parametrize("name", [*tidy_desk.BOTTLES, tidy_desk.TISSUE])
def test_bottles_and_tissue_are_picked_and_held_by_friction(env: TidyDeskEnv, reach: Reacher, name: str) -> None:
    env.reset("flat", 1)
    if name == tidy_desk.TISSUE:
        grasp = env.desk_state().centres[name].copy()
        grasp[2] = tidy_expert.FINGERTIP_BELOW_SITE + 0.004  # fingertips 4 mm above the desk
    else:
        grasp = tidy_expert.bottle_grasp(env.bottle_pose(name)[:3], env.config.desk.bottle)
    arm = "right" if grasp[0] > 0 else "left"
    acts = tidy_expert.pick(reach, env.state(), grasp, arm, lift=0.1)
    for a in acts:
        env.step(a)
    start = env.desk_state().centres[name] - kinematics.grasp_frames(env.state())[arm].position
    for a in [acts[-1]] * 20:
        env.step(a)
    s = env.desk_state()
    assert s.centres[name][2] > 0.07  # off the desk
    slip = s.centres[name] - kinematics.grasp_frames(env.state())[arm].position - start
    assert np.linalg.norm(slip) < 0.004  # under 4 mm in 1 s


def test_bottle_placed_inside_the_bag_stays_inside(env: TidyDeskEnv) -> None:
    env.reset("flat", 0)
    _inflate(env, 0.07)
    bag = env.bag_vertices()
    centre = bag[env.mesh.bottom[1:-1, 1:-1].ravel()].mean(axis=0)
    heading = env.layout.bag[2]
    # the bottle lies along the bag's length, its centre over the bag's middle
    axis = np.array([math.cos(heading), math.sin(heading), 0.0])
    lay = np.zeros(4)
    mujoco.mju_axisAngle2Quat(lay, np.cross([0.0, 0.0, 1.0], axis), math.pi / 2)
    env.set_bottle_pose("bottle_a", np.concatenate([centre + np.array([0, 0, 0.032]) - 0.07 * axis, lay]))
    _settle(env, 1.0)
    s = env.desk_state()
    assert tidy_task.in_bag_and_resting(s, "bottle_a", env.mesh)
    _settle(env, 1.0)
    assert tidy_task.in_bag_and_resting(env.desk_state(), "bottle_a", env.mesh)
    assert tidy_task.goal_checks(env.desk_state(), env.mesh)["bottle_1"]


def test_tissue_squashes_under_a_pressing_finger_and_springs_back(env: TidyDeskEnv, reach: Reacher) -> None:
    env.reset("flat", 0)
    before = env.desk_state().tissue_extent[2]
    c = env.desk_state().centres[tidy_desk.TISSUE]
    arm = "right" if c[0] > 0 else "left"
    down = rotations.top_down(0.0)
    for a in reach.move(env.state(), arm, c + np.array([0, 0, 0.09]), down, 0.0, 0.3):
        env.step(a)
    press = c + np.array([0.0, 0.0, 0.024 + before / 2 - 0.012])  # fingertips 12 mm into the tissue's top
    for a in reach.move(env.state(), arm, press, down, 0.0, 0.05):
        env.step(a)
    squashed = env.desk_state().tissue_extent[2]
    assert squashed < 0.8 * before
    for a in reach.move(env.state(), arm, c + np.array([0, 0, 0.12]), down, 0.0, 0.1):
        env.step(a)
    _settle(env, 0.5)
    assert env.desk_state().tissue_extent[2] > squashed + 0.3 * (before - squashed)


# ---- the checks on constructed states --------------------------------------------------------------------------
def _state(bag: np.ndarray, centres: dict[str, np.ndarray], speed: float = 0.0,
           gripper: tuple[float, float, float] = (0.0, 0.0, 0.5)) -> DeskState:
    names = (*tidy_desk.BOTTLES, tidy_desk.TISSUE)
    far = {n: np.array([0.5, 0.5, 0.0]) for n in names}
    far.update(centres)
    return DeskState(bag=bag, centres=far, speeds={n: speed for n in names},
                     grippers={"left": np.array(gripper), "right": np.array(gripper)},
                     tissue_extent=np.zeros(3))


def _opened(mesh: tidy_desk.BagMesh, c: tidy_desk.BagConfig, height: float) -> np.ndarray:
    p = mesh.points.copy()
    top = np.setdiff1d(mesh.top.ravel(), mesh.bottom.ravel())
    p[top, 2] += height * np.cos(math.pi * p[top, 0] / c.width) * np.sin(0.5 * math.pi * p[top, 1] / c.length)
    return p


def test_mouth_check_is_false_for_a_flat_bag_and_true_for_an_opened_one() -> None:
    c = tidy_desk.BagConfig()
    mesh = tidy_desk.bag_mesh(c)
    assert not tidy_task.mouth_open(mesh.points, mesh)
    assert not tidy_task.mouth_open(_opened(mesh, c, 0.05), mesh)  # 5 cm: too narrow for a bottle
    assert tidy_task.mouth_open(_opened(mesh, c, 0.1), mesh)


def test_inside_check_and_task_success_on_constructed_states() -> None:
    c = tidy_desk.BagConfig()
    mesh = tidy_desk.bag_mesh(c)
    bag = _opened(mesh, c, 0.1)
    inside = {"bottle_a": np.array([-0.04, 0.15, 0.03]), "bottle_b": np.array([0.04, 0.15, 0.03]),
              tidy_desk.TISSUE: np.array([0.0, 0.22, 0.02])}
    s = _state(bag, inside)
    assert tidy_task.goal_checks(s, mesh) == {"bag": True, "bottle_1": True, "bottle_2": True, "tissue": True}
    assert tidy_task.task_succeeded(s, mesh)
    # above the bag, beside it, or through its lip: outside
    for p in ((0.0, 0.15, 0.2), (0.2, 0.15, 0.02), (0.0, c.length + 0.5 * c.lip, 0.002)):
        assert not tidy_task.inside_bag(np.array(p), bag, mesh)
    one_out = _state(bag, {**inside, "bottle_b": np.array([0.3, 0.1, 0.03])})
    g = tidy_task.goal_checks(one_out, mesh)
    assert g["bottle_1"] and not g["bottle_2"] and not tidy_task.task_succeeded(one_out, mesh)
    # inside but still moving, or still in the gripper: not resting, so not done
    assert not tidy_task.task_succeeded(_state(bag, inside, speed=0.2), mesh)
    held = _state(bag, inside, gripper=(0.0, 0.22, 0.04))
    assert not tidy_task.goal_checks(held, mesh)["tissue"]


def test_task_file_has_the_paper_steps_in_order_each_with_a_goal_check() -> None:
    from trisystem import vocabulary

    v = vocabulary.load("tidy_desk")
    assert [s.text for s in v.subtasks if not s.recovery] == [
        "flatten and open the bag", "put the first bottle in the bag", "put the second bottle in the bag",
        "put the tissue in the bag"]
    assert [s.text for s in v.subtasks if s.recovery] == ["open the bag again"]
    assert v.scenarios == tidy_layouts.SCENARIOS
    c = tidy_desk.BagConfig()
    mesh = tidy_desk.bag_mesh(c)
    checks = tidy_task.goal_checks(_state(mesh.points, {}), mesh)
    assert {s.object for s in v.subtasks} <= set(checks)
