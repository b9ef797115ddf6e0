"""Names in `assets/gvrbot.xml` and the ids they resolve to, resolved once per compiled model; and the name, pair
and timestep checks every MJX vehicle (the tracked one, the car) shares."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np

ASSET_PATH = Path(__file__).resolve().parents[1] / "assets" / "gvrbot.xml"

CHASSIS_BODY = "chassis"
SLIDE_JOINTS = ("slide_x", "slide_y", "slide_z")   # world-frame translation of the chassis
ROT_JOINT = "rot"                                  # ball joint: chassis orientation
LEFT_WHEELS = ("wl0", "wl1", "wl2", "wl3")         # front to back; geom, joint and actuator share the name
RIGHT_WHEELS = ("wr0", "wr1", "wr2", "wr3")
WHEELS = LEFT_WHEELS + RIGHT_WHEELS
FLOOR_GEOM = "floor"                               # the flat scene's ground in the asset
HOME_KEY = "home"


@dataclasses.dataclass(frozen=True)
class ModelIds:
    """Indices into one compiled MjModel (and the mjx.Model made from it)."""

    chassis_body: int
    wheel_bodies: np.ndarray      # (8,) body ids, LEFT_WHEELS then RIGHT_WHEELS
    wheel_geoms: np.ndarray       # (8,)
    wheel_actuators: np.ndarray   # (8,)
    wheel_is_left: np.ndarray     # (8,) bool
    wheel_qvel: np.ndarray        # (8,) dof address of each wheel hinge
    slide_xy_dofs: np.ndarray     # (2,) dofs whose damping is the horizontal motion resistance
    ground_geoms: np.ndarray      # (G,) geoms that appear in a wheel-ground pair
    pair_wheel: np.ndarray        # (npair,) which wheel (0..7) each contact pair belongs to
    wheel_radius: float           # [m]
    half_track_width: float       # [m] lateral offset of each track's wheel row from the chassis origin
    wheel_x: np.ndarray           # (8,) longitudinal wheel positions in the chassis frame [m]


def name_id(model: mujoco.MjModel, objtype, name: str) -> int:
    """The id of a named object; ValueError if the model has none (any vehicle's model)."""
    i = mujoco.mj_name2id(model, objtype, name)
    if i < 0:
        raise ValueError(f"{objtype.name} {name!r} not found in the model")
    return int(i)



def wheel_pairs(model: mujoco.MjModel, wheel_geoms) -> tuple[np.ndarray, np.ndarray]:
    """(pair_wheel, ground_geoms): which wheel (index into ``wheel_geoms``) each contact pair belongs to, and the
    geoms the wheels touch. ValueError unless every pair is wheel-ground and every wheel has one."""
    geom_to_wheel = {int(g): i for i, g in enumerate(wheel_geoms)}
    pair_wheel, ground = [], set()
    for p in range(model.npair):
        g1, g2 = int(model.pair_geom1[p]), int(model.pair_geom2[p])
        if g2 in geom_to_wheel and g1 not in geom_to_wheel:
            pair_wheel.append(geom_to_wheel[g2]); ground.add(g1)
        elif g1 in geom_to_wheel and g2 not in geom_to_wheel:
            pair_wheel.append(geom_to_wheel[g1]); ground.add(g2)
        else:
            raise ValueError(f"contact pair {p} is not a wheel-ground pair")
    if model.npair == 0 or set(pair_wheel) != set(range(len(geom_to_wheel))):
        raise ValueError("every wheel needs at least one wheel-ground contact pair")
    return np.array(pair_wheel), np.array(sorted(ground))


def control_substeps(model: mujoco.MjModel, dt: float) -> int:
    """Physics steps per control period dt; ValueError unless dt is a positive multiple of the model's timestep."""
    timestep = float(model.opt.timestep)
    substeps = int(round(dt / timestep))
    if not dt > 0 or substeps < 1 or abs(substeps * timestep - dt) > 1e-9:
        raise ValueError(f"dt must be a positive multiple of the physics timestep {timestep}, got {dt}")
    return substeps


def resolve_ids(model: mujoco.MjModel) -> ModelIds:
    """Resolve every name once; raises ValueError if the model is not a gvrbot scene."""
    obj = mujoco.mjtObj
    wheel_geoms = np.array([name_id(model, obj.mjOBJ_GEOM, n) for n in WHEELS])
    wheel_bodies = np.array([int(model.geom_bodyid[g]) for g in wheel_geoms])
    joints = [name_id(model, obj.mjOBJ_JOINT, n) for n in WHEELS]
    slide = [name_id(model, obj.mjOBJ_JOINT, n) for n in SLIDE_JOINTS[:2]]
    pair_wheel, ground = wheel_pairs(model, wheel_geoms)
    radius = float(model.geom_size[wheel_geoms[0], 0])
    return ModelIds(
        chassis_body=name_id(model, obj.mjOBJ_BODY, CHASSIS_BODY),
        wheel_bodies=wheel_bodies,
        wheel_geoms=wheel_geoms,
        wheel_actuators=np.array([name_id(model, obj.mjOBJ_ACTUATOR, n) for n in WHEELS]),
        wheel_is_left=np.array([n in LEFT_WHEELS for n in WHEELS]),
        wheel_qvel=np.array([int(model.jnt_dofadr[j]) for j in joints]),
        slide_xy_dofs=np.array([int(model.jnt_dofadr[j]) for j in slide]),
        ground_geoms=ground,
        pair_wheel=pair_wheel,
        wheel_radius=radius,
        half_track_width=float(abs(model.body_pos[wheel_bodies[0], 1])),
        wheel_x=np.array(model.body_pos[wheel_bodies, 0]),
    )
