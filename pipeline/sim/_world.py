"""The world spec of the embedded tabletop and the six task layouts (paper Sec. IV-A).

World frame = robot base at the origin, z up, metres; the table top is the plane z = 0. Every object
is a set of primitive parts (see `_geometry`) posed by ``T_world_obj``, whose origin is the centre
of the object's bottom. A `WorldSpec` is plain data: it round-trips through JSON exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.core.config import TASKS
from pipeline.core.types import Camera
from pipeline.sim import _geometry as geo

# Camera: fixed, looking down at the workspace from in front of the robot.
CAMERA_EYE = (0.84, 0.02, 0.50)
CAMERA_TARGET = (0.44, 0.02, 0.05)
CAMERA_HFOV_DEG = 50.0

TABLE_X = (-0.8, 1.1)  # table extent in the world, metres
TABLE_Y = (-1.0, 1.0)

INSTRUCTIONS: dict[str, str] = {
    "stack": "stack the green block on top of the red block",
    "press": "press the stapler down",
    "hammer": "use the hammer to strike the orange block and knock it away",
    "place-securely": "place the yellow block on the red target without touching the water bottle",
    "open-lid": "open the lid of the container and put it down on the table",
    "pour": "pour the water from the cup into the bowl",
}

# The object the gripper takes in each task, and the one that should stay put (the reference the
# disappearance and wrong-object defects act on).
GRASP_OBJECT: dict[str, str] = {
    "stack": "green_block", "press": "stapler_arm", "hammer": "hammer",
    "place-securely": "block", "open-lid": "lid", "pour": "cup",
}
REFERENCE_OBJECT: dict[str, str] = {
    "stack": "red_block", "press": "stapler_base", "hammer": "block",
    "place-securely": "bottle", "open-lid": "container", "pour": "bowl",
}


@dataclass(frozen=True)
class PartSpec:
    """One primitive of an object, in the object frame."""

    kind: str  # "box" | "cylinder" | "tube"
    size: tuple[float, ...]  # box (sx, sy, sz); cylinder (r, h); tube (r_out, r_in, h, floor)
    offset: tuple[float, float, float]  # bottom centre of the part in the object frame
    color: tuple[float, float, float]  # RGB in [0, 1]
    material: str = "matte"  # "matte" | "plastic" | "metal" | "wood"

    def to_dict(self) -> dict[str, Any]:
        """As plain JSON-able data."""
        return {"kind": self.kind, "size": list(self.size), "offset": list(self.offset),
                "color": list(self.color), "material": self.material}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "PartSpec":
        """Inverse of `to_dict`."""
        return PartSpec(d["kind"], tuple(d["size"]), tuple(d["offset"]), tuple(d["color"]), d["material"])


@dataclass(frozen=True)
class ObjectSpec:
    """A rigid object (instance id 1..M) and its initial pose."""

    name: str
    instance_id: int
    parts: tuple[PartSpec, ...]
    T_world_obj: tuple[float, ...]  # 16 floats, row-major (4, 4) initial pose

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) initial pose."""
        return np.array(self.T_world_obj, dtype=np.float64).reshape(4, 4)

    def local_points(self) -> np.ndarray:
        """(N, 3) surface samples in the object frame."""
        return np.concatenate([geo.part_samples(p.kind, p.size) + np.array(p.offset) for p in self.parts])

    def local_vertices(self) -> np.ndarray:
        """(V, 3) vertices of every part, in the object's frame."""
        return np.concatenate([geo.part_mesh(p.kind, p.size)[0] + np.array(p.offset) for p in self.parts])

    def height(self) -> float:
        """Height of the object's top above its origin, metres."""
        return max(p.offset[2] + geo.part_top(p.kind, p.size) for p in self.parts)

    def to_dict(self) -> dict[str, Any]:
        """As plain JSON-able data."""
        return {"name": self.name, "instance_id": self.instance_id, "parts": [p.to_dict() for p in self.parts],
                "T_world_obj": list(self.T_world_obj)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "ObjectSpec":
        """Inverse of `to_dict`."""
        return ObjectSpec(d["name"], int(d["instance_id"]), tuple(PartSpec.from_dict(p) for p in d["parts"]),
                          tuple(float(v) for v in d["T_world_obj"]))


@dataclass(frozen=True)
class WorldSpec:
    """A task scene: camera, objects with initial poses, instruction, grasp target, task parameters."""

    task: str
    seed: int
    width: int
    height: int
    K: tuple[float, ...]  # 9 floats, row-major (3, 3) intrinsics
    T_world_cam: tuple[float, ...]  # 16 floats, row-major camera-to-world
    objects: tuple[ObjectSpec, ...]
    instruction: str
    grasp_object: str
    reference_object: str
    params: dict[str, Any] = field(default_factory=dict)  # task geometry: floats and lists of floats

    @property
    def camera(self) -> Camera:
        """The tabletop camera (K and T_world_cam)."""
        return Camera(K=np.array(self.K, dtype=np.float64).reshape(3, 3),
                      T_world_cam=np.array(self.T_world_cam, dtype=np.float64).reshape(4, 4),
                      width=self.width, height=self.height)

    @property
    def object_names(self) -> tuple[str, ...]:
        """Object names in instance-id order."""
        return tuple(o.name for o in self.objects)

    def index(self, name: str) -> int:
        """Position of the named object in `objects` (its instance id minus one)."""
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i
        raise KeyError(f"world {self.task!r} has no object {name!r}; objects: {', '.join(self.object_names)}")

    def obj(self, name: str) -> ObjectSpec:
        """The named object."""
        return self.objects[self.index(name)]

    def initial_poses(self) -> np.ndarray:
        """(M, 4, 4) initial object poses."""
        return np.stack([o.pose for o in self.objects])

    def to_dict(self) -> dict[str, Any]:
        """As plain JSON-able data (the session's evaluation-only folder)."""
        return {"task": self.task, "seed": self.seed, "width": self.width, "height": self.height,
                "K": list(self.K), "T_world_cam": list(self.T_world_cam),
                "objects": [o.to_dict() for o in self.objects], "instruction": self.instruction,
                "grasp_object": self.grasp_object, "reference_object": self.reference_object,
                "params": {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in self.params.items()}}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "WorldSpec":
        """Inverse of `to_dict`."""
        return WorldSpec(
            task=d["task"], seed=int(d["seed"]), width=int(d["width"]), height=int(d["height"]),
            K=tuple(float(v) for v in d["K"]), T_world_cam=tuple(float(v) for v in d["T_world_cam"]),
            objects=tuple(ObjectSpec.from_dict(o) for o in d["objects"]), instruction=d["instruction"],
            grasp_object=d["grasp_object"], reference_object=d["reference_object"],
            params={k: (list(v) if isinstance(v, list) else v) for k, v in d["params"].items()},
        )


# ----------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------


def make_camera(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, T_world_cam) of the fixed camera, OpenCV convention (x right, y down, z forward)."""
    eye, target = np.array(CAMERA_EYE), np.array(CAMERA_TARGET)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = geo.pose(np.stack([x, y, z], axis=1), eye)
    f = (width / 2.0) / np.tan(np.radians(CAMERA_HFOV_DEG) / 2.0)
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return K, T


# ----------------------------------------------------------------------------------------------
# Task layouts
# ----------------------------------------------------------------------------------------------

GREEN = (0.16, 0.62, 0.24)
RED = (0.80, 0.13, 0.12)
ORANGE = (0.95, 0.52, 0.10)
YELLOW = (0.95, 0.80, 0.16)
WOOD_HANDLE = (0.74, 0.52, 0.30)
STEEL = (0.40, 0.41, 0.44)
DARK_STEEL = (0.20, 0.20, 0.23)
BRIGHT_STEEL = (0.66, 0.67, 0.70)
BOTTLE_BLUE = (0.18, 0.40, 0.86)
WHITE = (0.93, 0.93, 0.92)
TEAL = (0.09, 0.55, 0.56)
PURPLE = (0.52, 0.26, 0.62)
CREAM = (0.92, 0.90, 0.82)
WATER = (0.30, 0.58, 0.92)
TERRACOTTA = (0.82, 0.46, 0.30)


def _obj(name: str, iid: int, parts: list[PartSpec], x: float, y: float, yaw: float, z: float = 0.0) -> ObjectSpec:
    T = geo.pose(geo.rot_z(yaw), [x, y, z])
    return ObjectSpec(name, iid, tuple(parts), tuple(float(v) for v in T.ravel()))


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _stack(rng: np.random.Generator) -> tuple[list[ObjectSpec], dict[str, Any]]:
    sr = 0.050 + _u(rng, -0.003, 0.003)
    sg = 0.040 + _u(rng, -0.003, 0.003)
    red = _obj("red_block", 1, [PartSpec("box", (sr, sr, sr * 0.9), (0, 0, 0), RED, "plastic")],
               0.47 + _u(rng, -0.04, 0.04), -0.08 + _u(rng, -0.04, 0.04), np.radians(_u(rng, -20, 20)))
    green = _obj("green_block", 2, [PartSpec("box", (sg, sg, sg), (0, 0, 0), GREEN, "plastic")],
                 0.40 + _u(rng, -0.04, 0.04), 0.12 + _u(rng, -0.04, 0.04), np.radians(_u(rng, -20, 20)))
    return [red, green], {}


def _press(rng: np.random.Generator) -> tuple[list[ObjectSpec], dict[str, Any]]:
    Lb, Wb, Hb = 0.160 + _u(rng, -0.004, 0.004), 0.042, 0.022 + _u(rng, -0.002, 0.002)
    La, Wa, Ha = Lb - 0.012, 0.036, 0.018
    gap = 0.006
    hinge = [-Lb / 2 + 0.012, 0.0, Hb + gap]
    base_parts = [
        PartSpec("box", (Lb, Wb, Hb), (0, 0, 0), DARK_STEEL, "metal"),
        PartSpec("box", (0.022, Wb * 0.8, Hb + gap), (-Lb / 2 + 0.011, 0, 0), DARK_STEEL, "metal"),
        PartSpec("box", (La - 0.03, Wa * 0.7, gap), (0.005, 0, Hb), BRIGHT_STEEL, "metal"),
    ]
    x, y, yaw = 0.46 + _u(rng, -0.04, 0.04), 0.0 + _u(rng, -0.06, 0.06), np.radians(90 + _u(rng, -15, 15))
    base = _obj("stapler_base", 1, base_parts, x, y, yaw)
    theta0 = np.radians(20.0 + _u(rng, -4.0, 4.0))
    arm_parts = [PartSpec("box", (La, Wa, Ha), (La / 2, 0, 0), BRIGHT_STEEL, "metal"),
                 PartSpec("box", (La * 0.5, Wa * 0.6, 0.003), (La * 0.62, 0, Ha), DARK_STEEL, "plastic")]
    T_arm = arm_pose(base.pose, hinge, theta0)
    arm = ObjectSpec("stapler_arm", 2, tuple(arm_parts), tuple(float(v) for v in T_arm.ravel()))
    return [base, arm], {"hinge_base": hinge, "arm_open_deg": float(np.degrees(theta0)),
                         "arm_length": La, "arm_height": Ha, "arm_width": Wa}


def arm_pose(T_world_base: np.ndarray, hinge_base: list[float], theta: float) -> np.ndarray:
    """Pose of the stapler arm opened by `theta` radians about its hinge (base y axis)."""
    Ry = geo.rot_axis(np.array([0.0, 1.0, 0.0]), -theta)
    return T_world_base @ geo.pose(Ry, hinge_base)


def _hammer(rng: np.random.Generator) -> tuple[list[ObjectSpec], dict[str, Any]]:
    Lh, wh = 0.170 + _u(rng, -0.004, 0.004), 0.024
    head = (0.032, 0.095 + _u(rng, -0.003, 0.003), 0.032)
    head_x = Lh / 2 + head[0] / 2 - 0.004
    parts = [PartSpec("box", (Lh, wh, 0.022), (0, 0, 0), WOOD_HANDLE, "wood"),
             PartSpec("box", head, (head_x, 0, 0), STEEL, "metal")]
    yaw = np.radians(_u(rng, -10, 10))
    hammer = _obj("hammer", 1, parts, 0.38 + _u(rng, -0.03, 0.03), 0.16 + _u(rng, -0.03, 0.03), yaw)
    sb = 0.045 + _u(rng, -0.003, 0.003)
    block = _obj("block", 2, [PartSpec("box", (sb, sb, sb), (0, 0, 0), ORANGE, "plastic")],
                 0.50 + _u(rng, -0.03, 0.03), -0.07 + _u(rng, -0.03, 0.03), np.radians(_u(rng, -20, 20)))
    strike = geo.rot_z(yaw) @ np.array([0.0, -1.0, 0.0])
    return [hammer, block], {"head_local": [head_x, 0.0, 0.0], "head_size": list(head),
                             "strike_dir": [float(strike[0]), float(strike[1]), 0.0]}


def _place(rng: np.random.Generator) -> tuple[list[ObjectSpec], dict[str, Any]]:
    sb = 0.040 + _u(rng, -0.003, 0.003)
    bx = 0.44 + _u(rng, -0.03, 0.03)
    block = _obj("block", 1, [PartSpec("box", (sb, sb, sb), (0, 0, 0), YELLOW, "plastic")],
                 bx + _u(rng, -0.02, 0.02), 0.17 + _u(rng, -0.02, 0.02), np.radians(_u(rng, -15, 15)))
    r, h = 0.032 + _u(rng, -0.002, 0.002), 0.20 + _u(rng, -0.005, 0.005)
    bottle_parts = [PartSpec("cylinder", (r, h), (0, 0, 0), BOTTLE_BLUE, "plastic"),
                    PartSpec("cylinder", (r + 0.0015, 0.05), (0, 0, h * 0.45), WHITE, "plastic"),
                    PartSpec("cylinder", (0.013, 0.022), (0, 0, h), WHITE, "plastic")]
    bottle = _obj("bottle", 2, bottle_parts, bx + _u(rng, -0.015, 0.015), _u(rng, -0.02, 0.02), 0.0)
    target = [bx + _u(rng, -0.02, 0.02), -0.17 + _u(rng, -0.02, 0.02)]
    return [block, bottle], {"target_xy": target, "target_radius": 0.03, "bottle_radius": r,
                             "bottle_height": h + 0.022}


def _open_lid(rng: np.random.Generator) -> tuple[list[ObjectSpec], dict[str, Any]]:
    r, h = 0.045 + _u(rng, -0.003, 0.003), 0.075 + _u(rng, -0.004, 0.004)
    x, y = 0.47 + _u(rng, -0.04, 0.04), -0.02 + _u(rng, -0.05, 0.05)
    container = _obj("container", 1, [PartSpec("cylinder", (r, h), (0, 0, 0), TEAL, "plastic"),
                                      PartSpec("cylinder", (r + 0.001, 0.008), (0, 0, h * 0.55), WHITE, "plastic")],
                     x, y, 0.0)
    lid_parts = [PartSpec("cylinder", (r + 0.004, 0.014), (0, 0, 0), PURPLE, "plastic"),
                 PartSpec("cylinder", (0.013, 0.022), (0, 0, 0.014), PURPLE, "plastic")]
    lid = _obj("lid", 2, lid_parts, x, y, 0.0, z=h)
    return [container, lid], {"seat": [x, y, h], "container_radius": r, "container_height": h}


def _pour(rng: np.random.Generator) -> tuple[list[ObjectSpec], dict[str, Any]]:
    rc, hc = 0.033 + _u(rng, -0.002, 0.002), 0.100 + _u(rng, -0.004, 0.004)
    cup = _obj("cup", 1, [PartSpec("tube", (rc, rc - 0.004, hc, 0.008), (0, 0, 0), CREAM, "plastic"),
                          PartSpec("cylinder", (rc - 0.0045, 0.055), (0, 0, 0.008), WATER, "plastic")],
               0.40 + _u(rng, -0.03, 0.03), 0.15 + _u(rng, -0.03, 0.03), np.radians(_u(rng, -30, 30)))
    rb, hb = 0.075 + _u(rng, -0.003, 0.003), 0.050 + _u(rng, -0.003, 0.003)
    bowl = _obj("bowl", 2, [PartSpec("tube", (rb, rb - 0.005, hb, 0.006), (0, 0, 0), TERRACOTTA, "matte")],
                0.49 + _u(rng, -0.03, 0.03), -0.10 + _u(rng, -0.03, 0.03), 0.0)
    return [cup, bowl], {"mouth_local": [0.0, 0.0, hc], "cup_radius": rc, "bowl_radius": rb - 0.005,
                         "bowl_height": hb}


_BUILDERS = {"stack": _stack, "press": _press, "hammer": _hammer, "place-securely": _place,
             "open-lid": _open_lid, "pour": _pour}


def make_world(task: str, seed: int, width: int = 320, height: int = 240) -> WorldSpec:
    """The scene of one of the six tasks, varied by `seed` (positions, small yaw, sizes by mm).

    Args:
        task: one of `pipeline.core.config.TASKS`.
        seed: any integer; the same (task, seed) gives the identical world.
        width: image width in pixels.
        height: image height in pixels.
    """
    if task not in TASKS:
        raise ValueError(f"make_world: unknown task {task!r}; expected one of {', '.join(TASKS)}")
    if width < 32 or height < 32:
        raise ValueError(f"make_world: width/height should be at least 32 px, got {width}x{height}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, TASKS.index(task)])
    objects, params = _BUILDERS[task](rng)
    K, T = make_camera(width, height)
    return WorldSpec(task=task, seed=int(seed), width=int(width), height=int(height),
                     K=tuple(float(v) for v in K.ravel()), T_world_cam=tuple(float(v) for v in T.ravel()),
                     objects=tuple(objects), instruction=INSTRUCTIONS[task], grasp_object=GRASP_OBJECT[task],
                     reference_object=REFERENCE_OBJECT[task],
                     params={k: ([float(x) for x in v] if isinstance(v, list) else float(v)) for k, v in params.items()})
