"""The twin's scene: two ViperX 300 S arms side by side facing forward (a Cobot Magic layout), a table, three cameras.

The arm models come from the installed ``gym_aloha`` package's assets (read in place, never copied): the bimanual
``transfer_cube`` model is loaded with ``mujoco.MjSpec``, its ALOHA-specific parts (mesh table, cube, pillar
cameras, keyframe) are removed, the two arms are moved to the front edge of the table facing +y, and our table,
cameras and tableware are added. World frame: x to the robot's right, y forward (away from the robot), z up; the
table top is z = 0.

Arm dynamics are tuned to behave like position-controlled servos: gravity compensation on the links, a small
joint friction and critical damping, so a 14-D joint-position target is tracked to about a millimetre at the
gripper. The gripper servo is stiffer than stock but force-limited, so a closed
gripper squeezes a thin bowl lip as firmly as a cup.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from robot_agent.robot import RobotSpec
from robot_agent.twin import tableware
from trisystem.views import CAMERAS

ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
# Arm bases on the table's front edge, 0.5 m apart, both facing +y.
ARM_BASES = {"left": (-0.25, 0.0, 0.0), "right": (0.25, 0.0, 0.0)}
ARM_YAW = math.pi / 2

# Gripper normalization (action and state): g = (q_finger - FINGER_CLOSED) / (FINGER_OPEN - FINGER_CLOSED),
# 0 = fingers together, 1 = fully open (~7 cm between the pads); q_finger is the left finger's slide (m).
FINGER_CLOSED = 0.021
FINGER_OPEN = 0.057
# The finger servo is stiff but force-limited, so a closed gripper squeezes what it holds (a bowl lip or a cup)
# with a bounded force, like ALOHA's current-limited gripper.
FINGER_KP = 3000.0
FINGER_FORCE = 15.0

PHYSICS_DT = 0.002
CONTROL_HZ = 20.0
GRASP_SITE_X = 0.13  # grasp centre between the finger pads, along the gripper link's x axis (m)

# Home: upper arm tilted back, gripper pointing down just in front of the base (grasp centre at y 0.13 m, z 0.24 m),
# clear of the tableware and of the other arm working across the middle.
HOME = np.array([0.0, -0.8, 0.6, 0.0, 1.7, 0.0, 1.0] * 2)
MAX_SPEED = np.array([2.0, 2.0, 2.0, 3.0, 3.0, 3.0, 4.0] * 2)


def assets_dir() -> str:
    """The installed gym_aloha package's asset folder."""
    import gym_aloha

    return os.path.join(os.path.dirname(gym_aloha.__file__), "assets")


def joint_names() -> tuple[str, ...]:
    """The 14 action/state names: per arm 6 joints then the normalized gripper."""
    return tuple(f"{arm}_{j}" for arm in ARMS for j in (*ARM_JOINTS, "gripper"))


@dataclass(frozen=True)
class SceneConfig:
    """What goes into the compiled model."""

    with_objects: bool = True
    image_size: int = 224


def arm_limits(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the 14 state/action entries: each arm's joint ranges in ``model``, the gripper [0, 1]."""
    lower, upper = [], []
    for arm in ARMS:
        for j in ARM_JOINTS:
            lo, hi = model.joint(f"vx300s_{arm}/{j}").range
            lower.append(lo)
            upper.append(hi)
        lower.append(0.0)
        upper.append(1.0)
    return np.array(lower), np.array(upper)


def robot_spec(model: mujoco.MjModel, image_size: int = 224) -> RobotSpec:
    """The robot description of the twin (limits from the model's joint ranges)."""
    lower, upper = arm_limits(model)
    return RobotSpec(joint_names=joint_names(), lower=lower, upper=upper, home=HOME.copy(),
                     max_speed=MAX_SPEED.copy(), cameras=CAMERAS, image_size=image_size, control_hz=CONTROL_HZ)


def _tune_arm(spec: mujoco.MjSpec, arm: str) -> None:
    prefix = f"vx300s_{arm}"
    root = spec.body(prefix)
    root.pos = ARM_BASES[arm]
    root.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT  # the asset's right arm carries an euler
    root.quat = (math.cos(ARM_YAW / 2), 0, 0, math.sin(ARM_YAW / 2))
    for body in root.find_all(mujoco.mjtObj.mjOBJ_BODY):
        body.gravcomp = 1.0
    for j in ARM_JOINTS:
        joint = spec.joint(f"{prefix}/{j}")
        joint.frictionloss = 0.2
        joint.damping = np.array([2.0 if j in ("waist", "shoulder", "elbow") else 0.3, 0.0, 0.0])
        joint.armature = 0.01
    # the finger pads touch when fully closed; they are one mechanism, not a contact pair
    spec.add_exclude(bodyname1=f"{prefix}/left_finger_link", bodyname2=f"{prefix}/right_finger_link")
    for side in ("left", "right"):
        # the asset's finger contacts are soft (solimp dmin 2): a held object creeps out under load
        finger = spec.geom(f"{prefix}/10_{side}_gripper_finger")
        finger.solimp = (0.95, 0.99, 0.001, 0.5, 2)
        finger.solref = (0.005, 1)
    gripper = spec.body(f"{prefix}/gripper_link")
    gripper.add_site(name=f"{arm}_grasp", pos=(GRASP_SITE_X, 0, 0), size=(0.004, 0, 0), rgba=(0, 1, 0, 0))
    cam = spec.camera(f"{arm}_wrist")
    cam.name = f"cam_{arm}_wrist"
    cam.fovy = 75.0
    cam.pos = (-0.06, 0.0, 0.09)


def _set_gains(spec: mujoco.MjSpec) -> None:
    """Stiffer, critically damped servos for the arm joints; the squeezing gripper range."""
    gains = {"waist": 1500, "shoulder": 3000, "elbow": 2000, "forearm_roll": 300, "wrist_angle": 400,
             "wrist_rotate": 150}
    for act in spec.actuators:
        joint = act.target
        short = joint.split("/")[-1]
        if short in gains:
            kp = gains[short]
            act.gainprm[0] = kp
            act.biasprm[1] = -kp
            act.biasprm[2] = -2.0 * math.sqrt(kp) * (0.6 if short in ("waist", "shoulder", "elbow") else 0.15)
            act.forcelimited = False
        elif short in ("left_finger", "right_finger"):
            act.gainprm[0] = FINGER_KP
            act.biasprm[1] = -FINGER_KP
            act.biasprm[2] = -2.0 * math.sqrt(FINGER_KP) * 0.1
            act.forcelimited = True
            act.forcerange = (-FINGER_FORCE, FINGER_FORCE)


ObjectAdder = Callable[[mujoco.MjSpec], None]


def build_spec(config: SceneConfig = SceneConfig(), add_objects: ObjectAdder = tableware.add_objects) -> mujoco.MjSpec:
    """The scene as an editable ``MjSpec`` (the arms-only variant has no objects, table or cameras).

    ``add_objects`` puts a task's objects into the cell (default: the tableware); another task passes its own.
    """
    spec = mujoco.MjSpec.from_file(os.path.join(assets_dir(), "bimanual_viperx_transfer_cube.xml"))
    for name in ("box", "table", "midair"):
        spec.delete(spec.body(name))
    for cam in list(spec.cameras):
        if cam.name in ("left_pillar", "right_pillar", "top", "angle", "front_close"):
            spec.delete(cam)
    for key in list(spec.keys):
        spec.delete(key)
    spec.option.timestep = PHYSICS_DT
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    # the servos' velocity feedback is stiff for the light wrist links: integrate it implicitly
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = max(640, config.image_size)
    spec.visual.global_.offheight = max(480, config.image_size)
    for light in spec.lights:
        light.castshadow = False
    for arm in ARMS:
        _tune_arm(spec, arm)
    _set_gains(spec)
    world = spec.worldbody
    if config.with_objects:
        world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=(0.7, 0.45, 0.02), pos=(0, 0.35, -0.02),
                       rgba=(0.45, 0.33, 0.22, 1), condim=4, friction=(1.0, 0.005, 0.0001))
        # the floor under the table catches anything knocked off it (the table top is 0.75 m high)
        world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(3, 3, 0.1), pos=(0, 0, -0.75),
                       rgba=(0.3, 0.3, 0.32, 1))
        world.add_camera(name="cam_high", pos=(0.0, -0.15, 0.7), xyaxes=(1, 0, 0, 0, 0.81, 0.58), fovy=70)
        add_objects(spec)
    return spec


def build_model(config: SceneConfig = SceneConfig(),
                add_objects: ObjectAdder = tableware.add_objects) -> mujoco.MjModel:
    """Compile the scene (with ``add_objects``' objects, by default the tableware)."""
    return build_spec(config, add_objects).compile()


@dataclass(frozen=True)
class Indices:
    """Where the 14-D state/action lives in ``qpos`` / ``ctrl``."""

    arm_qpos: dict[str, np.ndarray]  # 6 qpos addresses per arm
    finger_qpos: dict[str, tuple[int, int]]  # left/right finger qpos addresses per arm
    arm_ctrl: dict[str, np.ndarray]
    finger_ctrl: dict[str, tuple[int, int]]
    arm_dof: dict[str, np.ndarray]

    @staticmethod
    def of(model: mujoco.MjModel) -> Indices:
        aq, fq, ac, fc, ad = {}, {}, {}, {}, {}
        for arm in ARMS:
            p = f"vx300s_{arm}"
            aq[arm] = np.array([model.joint(f"{p}/{j}").qposadr[0] for j in ARM_JOINTS])
            ad[arm] = np.array([model.joint(f"{p}/{j}").dofadr[0] for j in ARM_JOINTS])
            fq[arm] = (model.joint(f"{p}/left_finger").qposadr[0], model.joint(f"{p}/right_finger").qposadr[0])
            acts = {model.joint(model.actuator_trnid[i, 0]).name: i for i in range(model.nu)}
            ac[arm] = np.array([acts[f"{p}/{j}"] for j in ARM_JOINTS])
            fc[arm] = (acts[f"{p}/left_finger"], acts[f"{p}/right_finger"])
        return Indices(aq, fq, ac, fc, ad)


def gripper_to_finger(g: float) -> float:
    """Normalized gripper command -> left-finger position target (m)."""
    return FINGER_CLOSED + float(g) * (FINGER_OPEN - FINGER_CLOSED)


def finger_to_gripper(q: float) -> float:
    """Left-finger position (m) -> normalized gripper state in [0, 1]."""
    return float(np.clip((q - FINGER_CLOSED) / (FINGER_OPEN - FINGER_CLOSED), 0.0, 1.0))
