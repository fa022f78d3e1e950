"""Cross-check of the torch simulator against MuJoCo on the valley scene.

The same 2 kg sphere (5 mm radius), with the same 20 N s/m damping and no gravity, is
pushed by a constant force (0, 10, -10) N from high up the left plate: it slides
diagonally down the plate, then along the bottom line. Both simulators run at 1 ms
with a semi-implicit Euler step (MuJoCo's ``Euler`` integrator treats joint damping
implicitly, as the torch simulator treats the robot's damping). MuJoCo's contact is
a soft constraint with an elliptic friction cone (condim 3); in steady sliding both
models put the friction on the cone, ``|f_t| = mu f_n``, and the normal force is
fixed by the push, so window averages of speed and forces must agree closely.

What differs, and bounds the tolerances: MuJoCo's stiff default contact makes the
sphere skip over the plates in a ~10 ms cycle of micro-bounces (contact in about a
third of the steps on one plate), so its per-step forces are impulsive and only
their window averages compare; its friction in the groove averages ``0.298 f_n``
rather than ``0.3 f_n`` (the soft constraint leaves a little slip unresisted). That
1 % of friction is about 1 % of the sliding speed along the bottom (the net push
there is 10 - 4.2 N). MuJoCo's tool cannot rotate (three slide joints); the torch
tool can, but the robot's rotational stiffness limits the friction-induced roll to
about 1e-3 rad, which moves the contact point by micrometres.
"""

import math

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")

from robot.sim import Simulator  # noqa: E402
from robot.sim.scenes import ValleyScene  # noqa: E402

RADIUS, MASS, DAMPING, FRICTION = 0.005, 2.0, 20.0, 0.3
LENGTH, WIDTH, THICKNESS = 1.0, 0.12, 0.01
PUSH = np.array([0.0, 10.0, -10.0])
START = np.array([-0.11, 0.02, 0.11 + RADIUS * math.sqrt(2.0)])  # touching the left plate
STEPS = 2000


def valley_xml() -> str:
    half_slope = WIDTH / math.sqrt(0.5) / 2.0
    geoms = []
    for name, side in (("left", -1.0), ("right", 1.0)):
        normal = np.array([-side, 0.0, 1.0]) * math.sqrt(0.5)
        up_slope = np.array([side, 0.0, 1.0]) * math.sqrt(0.5)
        centre = up_slope * half_slope + np.array([0.0, LENGTH / 2, 0.0]) - normal * THICKNESS
        geoms.append(
            f'<geom name="{name}" type="box" size="{half_slope} {LENGTH / 2} {THICKNESS}" '
            f'pos="{centre[0]} {centre[1]} {centre[2]}" euler="0 {-45 * side} 0" '
            f'friction="{FRICTION} 0 0" condim="3"/>'
        )
    joints = "".join(
        f'<joint name="{axis}" type="slide" axis="{direction}" damping="{DAMPING}"/>'
        for axis, direction in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
    )
    return f"""<mujoco><option timestep="0.001" gravity="0 0 0" integrator="Euler" cone="elliptic"/>
      <worldbody>{''.join(geoms)}
        <body name="tool" pos="{START[0]} {START[1]} {START[2]}">{joints}
          <geom type="sphere" size="{RADIUS}" mass="{MASS}" friction="{FRICTION} 0 0" condim="3"/>
        </body></worldbody></mujoco>"""


def run_mujoco() -> dict[str, np.ndarray]:
    model = mujoco.MjModel.from_xml_string(valley_xml())
    data = mujoco.MjData(model)
    tool = model.body("tool").id
    buffer = np.zeros(6)
    velocity, normal, friction = np.zeros((STEPS, 3)), np.zeros(STEPS), np.zeros((STEPS, 3))
    for step in range(STEPS):
        data.qfrc_applied[:] = PUSH
        mujoco.mj_step(model, data)
        for index in range(data.ncon):
            contact = data.contact[index]
            mujoco.mj_contactForce(model, data, index, buffer)
            frame = contact.frame.reshape(3, 3)
            # mj_contactForce gives the force on geom2 in the contact frame (row 0: normal).
            sign = 1.0 if model.geom_bodyid[contact.geom2] == tool else -1.0
            world = sign * (frame.T @ buffer[:3])
            normal[step] += buffer[0]
            friction[step] += world - (world @ frame[0]) * frame[0]
        velocity[step] = data.qvel
    return {"velocity": velocity, "normal": normal, "friction": friction}


def run_torch() -> dict[str, np.ndarray]:
    scene = ValleyScene(length=LENGTH, width=WIDTH, tool_radius=RADIUS, friction=FRICTION)
    sim = Simulator(scene.plate_set(), torch.tensor(START[None]), robot=scene.robot_parameters())
    command = torch.tensor([*PUSH, 0.0, 0.0, 0.0], dtype=torch.float64)
    velocity, normal, friction, touching = np.zeros((STEPS, 3)), np.zeros(STEPS), np.zeros((STEPS, 3)), np.zeros(STEPS)
    for step in range(STEPS):
        contact = sim.step(command)
        velocity[step] = sim.state.velocity[0].numpy()
        normal[step] = contact.normal_force[0].sum().item()
        friction[step] = contact.friction[0].sum(0).numpy()
        touching[step] = contact.touching[0].sum().item()
    return {"velocity": velocity, "normal": normal, "friction": friction, "touching": touching}


def window_means(run, window):
    velocity = run["velocity"][window]
    friction = run["friction"][window]
    speed = np.linalg.norm(velocity, axis=1).mean()
    normal = run["normal"][window].mean()
    friction_size = np.linalg.norm(friction.mean(0))
    direction = velocity.mean(0) / np.linalg.norm(velocity.mean(0))
    opposing = -(friction.mean(0) @ direction) / friction_size  # 1 when friction opposes the motion
    return speed, normal, friction_size, direction, opposing


def test_valley_sliding_agrees_with_mujoco():
    ours, theirs = run_torch(), run_mujoco()
    groove = int(np.argmax(ours["touching"] == 2))
    assert 500 < groove < 1000  # slid down the plate for 0.5-1 s
    # Windows start 3 and 4 damping time constants (m/D = 0.1 s) after each change,
    # where both runs are near their steady sliding.
    windows = {"plate": slice(300, groove - 30), "bottom": slice(groove + 400, STEPS)}
    expected = {
        # Steady sliding on one plate: f_n = |F.n| = 7.07 N; along the bottom: 2 x 7.07 N.
        "plate": (10.0 / math.sqrt(2.0)),
        "bottom": 10.0 * math.sqrt(2.0),
    }
    for stage, window in windows.items():
        speed, normal, friction, direction, opposing = window_means(ours, window)
        mj_speed, mj_normal, mj_friction, mj_direction, mj_opposing = window_means(theirs, window)
        # Ours is exact in steady state: normal force from the push, friction on the cone.
        assert normal == pytest.approx(expected[stage], rel=1e-3)
        assert friction == pytest.approx(FRICTION * normal, rel=1e-3)
        # MuJoCo's averages of impulsive micro-bounce forces: within 3 % (observed 0.1-1.1 %).
        assert mj_normal == pytest.approx(normal, rel=0.03)
        assert mj_friction == pytest.approx(friction, rel=0.03)
        # Speeds: 1 % of friction is 0.7 % of the bottom speed (net push 5.8 N of 10 N);
        # allow 3 % (observed: 0.01 % on the plate, 0.8 % along the bottom).
        assert mj_speed == pytest.approx(speed, rel=0.03)
        # Same direction of motion (within 3 degrees) and friction opposing it in both.
        assert direction @ mj_direction > math.cos(math.radians(3.0))
        assert opposing > 0.999 and mj_opposing > 0.99
