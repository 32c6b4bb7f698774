"""The simulated bilateral FR3 rig as one MuJoCo model, built with ``MjSpec``.

Two FR3 arms from franky-sim's MuJoCo Menagerie MJCF (hand and fingers removed, position servos
replaced by torque motors, firmware-style gravity compensation through the actuators), a rigid
eraser on the follower flange, a whiteboard about 45 degrees from vertical in front of the
follower carrying a left (red) and a right (blue) ink mark drawn as a grid of small non-colliding
cells, a fixed scene camera and a wrist camera. 1 kHz physics.

Frames: the world is the follower base frame (z up, the follower base at the origin). The leader
base sits at ``SceneConfig.leader_base`` (a pure translation), and leader poses are reported in the
leader's own base frame. The board frame has its origin at the board centre on the wiping surface,
axes ``[u, v, n]`` (columns of ``base_R_board``): ``u`` horizontal, pointing to the robot's right
(the right mark has ``u > 0``), ``v`` up the slope, ``n`` the surface normal towards the robot.
The flange frame is ``link8`` (0.107 m past joint 7 on its axis, z along the flange axis); the TCP
is the centre of the eraser's wiping face, ``tcp_offset`` along flange z.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from compliance.robot_model import fr3_mjcf_path
from hardware.mujoco_fr3.meshes import decimated_obj
from hardware.rig import CameraConfig

ARMS = ("follower", "leader")

#: MuJoCo geom group of the arms' visual meshes.
ARM_VISUAL_GROUP = 2
#: The leader's visual meshes: a group MuJoCo's default view options hide. The leader stands
#: behind the follower, out of every session camera's view, yet its ~230k mesh triangles would
#: still be rasterized on each CPU render (about 40 % of a 64 px frame's cost).
LEADER_VISUAL_GROUP = 4
N_JOINTS = 7
TIMESTEP = 0.001
#: Flange (``link8``) position on joint 7's axis (m), as in franka_description.
FLANGE_Z = 0.107
#: Nominal link-side friction of the Menagerie model (per joint): viscous N m s/rad, Coulomb N m.
MENAGERIE_DAMPING = np.full(N_JOINTS, 0.21)
MENAGERIE_FRICTIONLOSS = np.array([1.137, 1.137, 1.137, 1.137, 0.763, 0.44, 0.248])
#: FR3 torque limits (N m).
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])

# Collision bits: the board collides with the eraser pad (bit 0) and the follower's links (bit 1).
_BIT_ERASER = 1
_BIT_LINKS = 2


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class InkMark:
    """A rectangular ink mark on the board, in board coordinates (m)."""

    name: str  # "left" | "right"
    center_uv: tuple[float, float]
    size_uv: tuple[float, float]
    rgba: tuple[float, float, float, float]

    def rect_uv(self) -> list[float]:
        """``[u_min, v_min, u_max, v_max]`` (m)."""
        (cu, cv), (su, sv) = self.center_uv, self.size_uv
        return [cu - su / 2, cv - sv / 2, cu + su / 2, cv + sv / 2]


@dataclass(frozen=True)
class EraserConfig:
    """A rigid whiteboard eraser on an adapter, bolted to the follower flange.

    The wiping pad is ``pad_size`` (along its short and long axis) and the whole tool is
    ``adapter_length + block_height`` long, so the TCP (pad centre) is that far along flange z.
    Mass and centre of mass are the truth a payload calibration should recover; the CoM is
    deliberately off the flange axis (a clip on one side).
    """

    mass: float = 0.42  # kg
    com_flange: tuple[float, float, float] = (0.012, -0.008, 0.040)  # m, link8 frame
    pad_size: tuple[float, float] = (0.05, 0.10)  # m, (short, long) axis of the pad
    block_height: float = 0.040  # m
    adapter_length: float = 0.025  # m
    yaw_deg: float = -45.0  # pad short axis relative to flange x (deg)

    @property
    def tcp_offset(self) -> float:
        return self.adapter_length + self.block_height

    def inertia_diag(self) -> np.ndarray:
        """Principal inertia (3,) kg m^2 about the CoM, as a solid block of the tool's size."""
        a, b = self.pad_size
        c = self.tcp_offset
        m = self.mass
        return m / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])


@dataclass(frozen=True)
class CameraPose:
    """Where a named camera sits: fixed in the world or on the follower flange."""

    mount: str  # "world" | "flange"
    pos: tuple[float, float, float]
    target: tuple[float, float, float]  # point looked at, same frame as pos
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fovy: float = 45.0


DEFAULT_CAMERA_POSES: dict[str, CameraPose] = {
    # Above and behind the follower, looking down the board: both marks in view, "left" on the
    # image's left, the arm entering from the bottom.
    "scene": CameraPose("world", (0.40, 0.0, 1.40), (0.58, 0.0, 0.58), up=(1.0, 0.0, 0.0), fovy=55.0),
    # On the flange beside the eraser, looking along the tool at the board.
    "wrist": CameraPose("flange", (0.0, 0.11, 0.0), (0.0, 0.0, 0.35), up=(1.0, 0.0, 0.0), fovy=75.0),
}


@dataclass(frozen=True)
class SceneConfig:
    """Geometry of the rig. Lengths in m, angles in degrees."""

    # High enough that the wiping postures keep the wrist away from its singularity (q6 near pi
    # for a tool pitched like the forearm) and the coupling's Cartesian stiffness along the
    # board normal moderate (a folded arm is very stiff along the tool axis).
    board_center: tuple[float, float, float] = (0.55, 0.0, 0.60)
    board_tilt_deg: float = 45.0  # from vertical
    board_size: tuple[float, float] = (0.60, 0.40)  # (u, v)
    board_thickness: float = 0.02
    # Pad friction, applied by the rig as regularised Coulomb friction at the TCP:
    # F_t = -mu N tanh(|v_t| / v0) v_t/|v_t|, torsion -mu r_t N tanh(w_n / w0).
    board_friction: float = 0.45  # felt on melamine
    friction_v0: float = 0.005  # m/s
    friction_torsion_radius: float = 0.02  # m
    friction_w0: float = 0.05  # rad/s
    board_solref: tuple[float, float] = (0.004, 1.0)
    board_solimp: tuple[float, float, float] = (0.9, 0.95, 0.001)
    marks: tuple[InkMark, ...] = (
        InkMark("left", (-0.12, 0.0), (0.10, 0.06), (0.85, 0.08, 0.06, 1.0)),
        InkMark("right", (0.12, 0.0), (0.10, 0.06), (0.06, 0.18, 0.85, 1.0)),
    )
    ink_cell: float = 0.0075  # ink grid resolution (m); each cell is a geom, which costs step time
    eraser: EraserConfig = field(default_factory=EraserConfig)
    leader_base: tuple[float, float, float] = (-1.6, 0.0, 0.0)
    camera_poses: dict[str, CameraPose] = field(default_factory=lambda: dict(DEFAULT_CAMERA_POSES))
    # Grid (m) on which the arms' visual meshes are simplified for the cameras (hardware.mujoco_fr3.meshes;
    # 0: the original meshes). Visual geoms only: no effect on the physics.
    camera_mesh_cell: float = 0.004

    def __post_init__(self) -> None:
        if not 0.0 < self.board_tilt_deg < 90.0:
            raise ValueError(f"board_tilt_deg: expected in (0, 90), found {self.board_tilt_deg}")
        if self.ink_cell <= 0.0:
            raise ValueError(f"ink_cell: expected > 0 m, found {self.ink_cell}")
        if not (self.camera_mesh_cell >= 0.0 and math.isfinite(self.camera_mesh_cell)):
            raise ValueError(f"camera_mesh_cell: expected a grid size >= 0 m (0: original meshes), found {self.camera_mesh_cell}")
        names = [m.name for m in self.marks]
        if sorted(names) != ["left", "right"]:
            raise ValueError(f"marks: expected one 'left' and one 'right' mark, found {names}")
        hu, hv = self.board_size[0] / 2, self.board_size[1] / 2
        for m in self.marks:
            u0, v0, u1, v1 = m.rect_uv()
            if u0 < -hu or u1 > hu or v0 < -hv or v1 > hv:
                raise ValueError(f"marks[{m.name}]: rectangle {m.rect_uv()} leaves the board {self.board_size}")

    @property
    def tcp_offset(self) -> float:
        return self.eraser.tcp_offset

    @property
    def base_R_board(self) -> np.ndarray:
        """(3, 3) columns ``[u, v, n]`` of the board frame in the follower base frame."""
        a = np.deg2rad(self.board_tilt_deg)
        n = np.array([-np.sin(a), 0.0, np.cos(a)])
        u = np.array([0.0, -1.0, 0.0])
        v = np.cross(n, u)
        return np.column_stack([u, v, n])

    def board_to_base(self, uvw: np.ndarray) -> np.ndarray:
        """Board coordinates (..., 3) -> base-frame points (..., 3)."""
        return np.asarray(self.board_center) + np.asarray(uvw) @ self.base_R_board.T

    def base_to_board(self, p: np.ndarray) -> np.ndarray:
        """Base-frame points (..., 3) -> board coordinates (..., 3)."""
        return (np.asarray(p) - np.asarray(self.board_center)) @ self.base_R_board

    def mark(self, name: str) -> InkMark:
        for m in self.marks:
            if m.name == name:
                return m
        raise KeyError(f"no ink mark {name!r}; marks: {[m.name for m in self.marks]}")

    def to_settings(self) -> dict:
        return {
            "board_center_m": list(self.board_center),
            "board_tilt_deg": self.board_tilt_deg,
            "board_size_m": list(self.board_size),
            "board_thickness_m": self.board_thickness,
            "board_friction": self.board_friction,
            "friction_model": {
                "kind": "regularised Coulomb at the TCP",
                "mu": self.board_friction,
                "v0_m_s": self.friction_v0,
                "torsion_radius_m": self.friction_torsion_radius,
                "w0_rad_s": self.friction_w0,
            },
            "base_R_board": self.base_R_board.tolist(),
            "ink_marks_uv": {m.name: m.rect_uv() for m in self.marks},
            "ink_cell_m": self.ink_cell,
            "leader_base_m": list(self.leader_base),
            "eraser": {
                "pad_size_m": list(self.eraser.pad_size),
                "block_height_m": self.eraser.block_height,
                "adapter_length_m": self.eraser.adapter_length,
                "yaw_deg": self.eraser.yaw_deg,
            },
            "camera_poses": {k: asdict(v) for k, v in self.camera_poses.items()},
        }


MISMATCH_PARTS = ("inertials", "viscous", "coulomb")  # what the simulated arms may get wrong


def check_mismatch_parts(parts, name: str = "mismatch_parts") -> None:
    """Raise ValueError naming ``name`` unless every entry of ``parts`` is in ``MISMATCH_PARTS``."""
    unknown = sorted(set(parts) - set(MISMATCH_PARTS))
    if unknown:
        raise ValueError(f"{name}: expected names from {MISMATCH_PARTS}, found {unknown}")


@dataclass(frozen=True)
class ModelMismatch:
    """How the simulated arms differ from the nominal pinocchio model, per arm and link.

    ``mass_scale`` (2, 7) multiplies each link mass; ``com_shift`` (2, 7, 3) m is added to each
    link CoM (link frame); ``viscous`` (2, 7) N m s/rad and ``coulomb`` (2, 7) N m are link-side
    friction, which the joint torque sensors see. Row 0 is the follower, row 1 the leader.
    """

    seed: int
    mass_scale: np.ndarray
    com_shift: np.ndarray
    viscous: np.ndarray
    coulomb: np.ndarray

    @classmethod
    def sample(
        cls,
        seed: int,
        mass_rel_sigma: float = 0.02,
        com_sigma: float = 0.002,
        friction_rel_sigma: float = 0.2,
        coulomb_scale: float = 0.15,
    ) -> ModelMismatch:
        """Seeded draw: masses by a few percent, CoMs by a few mm, friction around Menagerie's."""
        rng = np.random.default_rng([int(seed), 0x5EED])
        mass_scale = 1.0 + np.clip(rng.normal(0.0, mass_rel_sigma, (2, N_JOINTS)), -3 * mass_rel_sigma, 3 * mass_rel_sigma)
        com_shift = np.clip(rng.normal(0.0, com_sigma, (2, N_JOINTS, 3)), -3 * com_sigma, 3 * com_sigma)
        f = np.exp(rng.normal(0.0, friction_rel_sigma, (2, 2, N_JOINTS)))
        viscous = MENAGERIE_DAMPING * f[:, 0]
        coulomb = coulomb_scale * MENAGERIE_FRICTIONLOSS * f[:, 1]
        return cls(int(seed), mass_scale, com_shift, viscous, coulomb)

    @classmethod
    def none(cls) -> ModelMismatch:
        """No mismatch and no friction: the simulated arms equal the nominal model."""
        z = np.zeros((2, N_JOINTS))
        return cls(-1, np.ones((2, N_JOINTS)), np.zeros((2, N_JOINTS, 3)), z.copy(), z.copy())

    def only(self, parts: tuple[str, ...]) -> ModelMismatch:
        """This draw with the parts not in ``parts`` (names from ``MISMATCH_PARTS``) removed:
        ``inertials`` (masses and CoMs), ``viscous`` and ``coulomb`` (link-side friction).
        Removing parts one at a time gives an error budget of an estimator."""
        check_mismatch_parts(parts, "parts")
        keep = set(parts)
        z = np.zeros_like(self.viscous)
        return ModelMismatch(
            self.seed,
            self.mass_scale.copy() if "inertials" in keep else np.ones_like(self.mass_scale),
            self.com_shift.copy() if "inertials" in keep else np.zeros_like(self.com_shift),
            self.viscous.copy() if "viscous" in keep else z.copy(),
            self.coulomb.copy() if "coulomb" in keep else z.copy(),
        )

    def to_settings(self) -> dict:
        return {
            "seed": self.seed,
            "mass_scale": self.mass_scale.tolist(),
            "com_shift_m": self.com_shift.tolist(),
            "viscous_Nms_per_rad": self.viscous.tolist(),
            "coulomb_Nm": self.coulomb.tolist(),
            "arms": list(ARMS),
        }


@lru_cache(maxsize=1)
def _link0_inertial() -> tuple[float, list[float], list[float], list[float]]:
    """(mass kg, ipos (3,) m, iquat (4,) wxyz, principal inertia (3,) kg m^2) of the FR3 base link
    as MuJoCo infers it from the original meshes."""
    path = fr3_mjcf_path()
    spec = mujoco.MjSpec.from_file(str(path))
    spec.meshdir = str(path.parent / "meshes")
    b = spec.compile().body("fr3_link0")
    return float(b.mass[0]), b.ipos.tolist(), b.iquat.tolist(), b.inertia.tolist()


def _arm_spec(role: str, mismatch: ModelMismatch, scene: SceneConfig) -> mujoco.MjSpec:
    """One FR3 arm: torque-ready, gravity compensated, with flange/TCP bodies (and the eraser)."""
    path = fr3_mjcf_path()
    spec = mujoco.MjSpec.from_file(str(path))
    spec.meshdir = str(path.parent / "meshes")
    for a in list(spec.actuators):
        spec.delete(a)
    for k in list(spec.keys):
        spec.delete(k)
    for e in list(spec.equalities):
        spec.delete(e)
    for t in list(spec.tendons):
        spec.delete(t)
    spec.delete(spec.body("hand"))
    for mesh in list(spec.meshes):
        if mesh.name.startswith(("hand", "finger")):
            spec.delete(mesh)
        elif scene.camera_mesh_cell > 0 and mesh.file.endswith("_vis.obj"):
            v, f = decimated_obj(Path(spec.meshdir) / mesh.file, scene.camera_mesh_cell)
            if len(f) >= 3 * 4:  # a part smaller than a few cells keeps its original mesh
                mesh.uservert, mesh.userface = v, f
                mesh.file = ""

    if scene.camera_mesh_cell > 0:
        # link0 has no inertial of its own (its meshes give its mass): pin the original one.
        mass, ipos, iquat, inertia = _link0_inertial()
        b0 = spec.body("fr3_link0")
        b0.explicitinertial = True
        b0.mass, b0.ipos, b0.iquat, b0.inertia = mass, ipos, iquat, inertia
    arm = ARMS.index(role)
    for b in spec.bodies:
        b.gravcomp = 1.0
    for i in range(N_JOINTS):
        j = spec.joint(f"fr3_joint{i + 1}")
        j.actgravcomp = 1
        j.damping = [float(mismatch.viscous[arm, i]), 0.0, 0.0]
        j.frictionloss = float(mismatch.coulomb[arm, i])
        body = spec.body(f"fr3_link{i + 1}")
        body.mass = float(body.mass * mismatch.mass_scale[arm, i])
        body.ipos = np.asarray(body.ipos) + mismatch.com_shift[arm, i]
    for g in spec.geoms:
        if g.contype or g.conaffinity:  # collision meshes: only the follower's touch the board
            g.contype = _BIT_LINKS if role == "follower" else 0
            g.conaffinity = 0
        elif role == "leader" and g.group == ARM_VISUAL_GROUP:
            g.group = LEADER_VISUAL_GROUP

    link7 = spec.body("fr3_link7")
    flange = link7.add_body(name="flange", pos=[0.0, 0.0, FLANGE_Z])
    flange.gravcomp = 1.0  # the configured end-effector load is compensated like the links
    er = scene.eraser
    flange.add_body(name="tcp", pos=[0.0, 0.0, er.tcp_offset])
    if role == "follower":
        yaw = np.deg2rad(er.yaw_deg)
        q_yaw = _quat_wxyz(_rot_z(yaw))
        flange.mass = er.mass
        flange.ipos = np.asarray(er.com_flange, dtype=float)
        flange.iquat = q_yaw
        flange.inertia = er.inertia_diag()
        flange.explicitinertial = True
        a, b = er.pad_size
        flange.add_geom(
            name="eraser_adapter", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.03, er.adapter_length / 2, 0], pos=[0, 0, er.adapter_length / 2],
            rgba=[0.25, 0.25, 0.27, 1], contype=0, conaffinity=0, mass=0, group=2,
        )
        flange.add_geom(
            name="eraser_block", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[a / 2, b / 2, (er.block_height - 0.006) / 2],
            pos=[0, 0, er.adapter_length + (er.block_height - 0.006) / 2], quat=q_yaw,
            rgba=[0.10, 0.35, 0.75, 1], contype=0, conaffinity=0, mass=0, group=2,
        )
        # The felt pad is the only colliding part of the eraser; its outer face is the TCP.
        # Contacts are frictionless: the rig applies the pad's friction itself (see
        # ``SceneConfig.board_friction``), because MuJoCo's constraint friction makes a sliding
        # flat pad hop (stick-slip chatter) under a compliant arm.
        flange.add_geom(
            name="eraser_pad", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[a / 2, b / 2, 0.003], pos=[0, 0, er.tcp_offset - 0.003], quat=q_yaw,
            rgba=[0.92, 0.92, 0.90, 1], contype=_BIT_ERASER, conaffinity=0, mass=0, group=2, condim=1,
        )
        # The clip that puts the CoM off axis (visual).
        flange.add_geom(
            name="eraser_clip", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.006, 0.012, 0.015],
            pos=[0.032, -0.02, 0.035], rgba=[0.6, 0.6, 0.62, 1], contype=0, conaffinity=0,
            mass=0, group=2,
        )
    return spec


def _look_at_quat(pos: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """MuJoCo camera orientation (wxyz): looks along -z, y up."""
    z = _unit(np.asarray(pos, float) - np.asarray(target, float))
    x = _unit(np.cross(np.asarray(up, float), z))
    y = np.cross(z, x)
    return _quat_wxyz(np.column_stack([x, y, z]))


def _camera_id(model: mujoco.MjModel, name: str) -> int:
    for candidate in (name, f"follower/{name}"):
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, candidate)
        if cid >= 0:
            return cid
    raise KeyError(f"camera {name!r} not in the model")


@dataclass
class SceneIndex:
    """Addresses into the compiled model (all resolved once, used every step)."""

    qpos: dict[str, np.ndarray]  # arm -> (7,) qpos addresses
    dof: dict[str, np.ndarray]  # arm -> (7,) dof addresses
    actuator: dict[str, np.ndarray]  # arm -> (7,) actuator ids
    tcp_body: dict[str, int]
    flange_body: dict[str, int]
    eraser_geom: int
    board_geom: int
    contact_sensor_adr: int
    ink_geoms: dict[str, np.ndarray]  # mark -> (nv, nu) geom ids
    ink_cells_uv: dict[str, np.ndarray]  # mark -> (nv, nu, 2) cell centres (m)
    cameras: dict[str, int]
    armature: np.ndarray  # (14,) follower then leader


def build_model(
    scene: SceneConfig,
    mismatch: ModelMismatch,
    cameras: list[CameraConfig] | tuple[CameraConfig, ...] = (),
) -> tuple[mujoco.MjModel, SceneIndex]:
    """Compile the two-arm rig. Returns the model and its index."""
    for cam in cameras:
        if cam.name not in scene.camera_poses:
            raise ValueError(f"cameras: no pose for camera {cam.name!r}; known: {sorted(scene.camera_poses)}")
        if cam.width <= 0 or cam.height <= 0:
            raise ValueError(f"cameras[{cam.name}]: expected positive width/height, found {cam.width}x{cam.height}")
    world = mujoco.MjSpec()
    world.modelname = "fr3_bilateral_wiping"
    world.option.timestep = TIMESTEP
    world.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    world.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    world.visual.global_.offwidth = max([640] + [c.width for c in cameras])
    world.visual.global_.offheight = max([480] + [c.height for c in cameras])
    # No multisampling: on a software GL it was 60 % of a frame (64 px: 48.6 -> 19.6 ms scene,
    # 56.1 -> 23.2 ms wrist); recordings, policies and scoring all see the same unblended edges.
    world.visual.quality.offsamples = 0
    world.visual.headlight.ambient = [0.35, 0.35, 0.35]
    world.visual.headlight.diffuse = [0.5, 0.5, 0.5]

    wb = world.worldbody
    wb.add_light(name="sun", pos=[0.2, 0.3, 2.2], dir=[0.1, -0.1, -1.0], diffuse=[0.6, 0.6, 0.6])
    wb.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.5, 2.5, 0.05],
        rgba=[0.55, 0.52, 0.48, 1], contype=0, conaffinity=0,
    )
    R = scene.base_R_board
    q_board = _quat_wxyz(R)
    c = np.asarray(scene.board_center, float)
    n = R[:, 2]
    hu, hv = scene.board_size[0] / 2, scene.board_size[1] / 2
    wb.add_geom(
        name="board", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hu, hv, scene.board_thickness / 2], pos=c - n * scene.board_thickness / 2, quat=q_board,
        rgba=[0.97, 0.97, 0.96, 1], contype=0, conaffinity=_BIT_ERASER | _BIT_LINKS, condim=1,
        solref=list(scene.board_solref),
        solimp=list(scene.board_solimp) + [0.5, 2.0],
    )
    # A stand under the board (visual).
    bottom = scene.board_to_base(np.array([0.0, -hv, -scene.board_thickness]))
    wb.add_geom(
        name="board_stand", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, hu * 0.8, bottom[2] / 2],
        pos=[bottom[0] + 0.02, bottom[1], bottom[2] / 2], rgba=[0.3, 0.3, 0.32, 1], contype=0, conaffinity=0,
    )
    cell = scene.ink_cell
    ink_names: dict[str, list[list[str]]] = {}
    ink_uv: dict[str, np.ndarray] = {}
    for mark in scene.marks:
        u0, v0, u1, v1 = mark.rect_uv()
        nu = max(1, int(round((u1 - u0) / cell)))
        nv = max(1, int(round((v1 - v0) / cell)))
        us = u0 + (np.arange(nu) + 0.5) * (u1 - u0) / nu
        vs = v0 + (np.arange(nv) + 0.5) * (v1 - v0) / nv
        uv = np.stack(np.meshgrid(us, vs, indexing="xy"), axis=-1)  # (nv, nu, 2)
        ink_uv[mark.name] = uv
        names = []
        for iv in range(nv):
            row = []
            for iu in range(nu):
                name = f"ink_{mark.name}_{iv}_{iu}"
                p = scene.board_to_base(np.array([uv[iv, iu, 0], uv[iv, iu, 1], 0.0004]))
                wb.add_geom(
                    name=name, type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[(u1 - u0) / nu / 2, (v1 - v0) / nv / 2, 0.0003], pos=p, quat=q_board,
                    rgba=list(mark.rgba), contype=0, conaffinity=0, group=1,
                )
                row.append(name)
            names.append(row)
        ink_names[mark.name] = names

    for cam in cameras:
        pose = scene.camera_poses[cam.name]
        if pose.mount == "world":
            wb.add_camera(
                name=cam.name, pos=list(pose.pos), quat=_look_at_quat(np.array(pose.pos), np.array(pose.target), np.array(pose.up)),
                fovy=pose.fovy, resolution=[cam.width, cam.height],
            )

    for role, base in (("follower", (0.0, 0.0, 0.0)), ("leader", scene.leader_base)):
        arm = _arm_spec(role, mismatch, scene)
        if role == "follower":
            for cam in cameras:
                pose = scene.camera_poses[cam.name]
                if pose.mount == "flange":
                    arm.body("flange").add_camera(
                        name=cam.name, pos=list(pose.pos),
                        quat=_look_at_quat(np.array(pose.pos), np.array(pose.target), np.array(pose.up)),
                        fovy=pose.fovy, resolution=[cam.width, cam.height],
                    )
        frame = wb.add_frame(pos=list(base))
        frame.attach_body(arm.body("base"), f"{role}/", "")
    for role in ARMS:
        for i in range(N_JOINTS):
            act = world.add_actuator(
                name=f"{role}/motor{i + 1}", target=f"{role}/fr3_joint{i + 1}",
                trntype=mujoco.mjtTrn.mjTRN_JOINT,
            )
            act.set_to_motor()
            act.ctrllimited = 1
            act.ctrlrange = [-TAU_MAX[i], TAU_MAX[i]]
    world.add_sensor(
        name="eraser_contact", type=mujoco.mjtSensor.mjSENS_CONTACT,
        objtype=mujoco.mjtObj.mjOBJ_GEOM, objname="follower/eraser_pad",
        reftype=mujoco.mjtObj.mjOBJ_GEOM, refname="board",
        intprm=[2 | 4 | 16, 3, 1],  # force, torque, point; net force of all contacts
    )
    model = world.compile()

    def jid(role, i):
        return model.joint(f"{role}/fr3_joint{i + 1}").id

    qpos = {r: np.array([model.jnt_qposadr[jid(r, i)] for i in range(N_JOINTS)]) for r in ARMS}
    dof = {r: np.array([model.jnt_dofadr[jid(r, i)] for i in range(N_JOINTS)]) for r in ARMS}
    expected = {"follower": np.arange(7), "leader": np.arange(7, 14)}
    for r in ARMS:
        if not (np.array_equal(qpos[r], expected[r]) and np.array_equal(dof[r], expected[r])):
            raise RuntimeError(f"model layout: {r} joints at qpos {qpos[r]}, dofs {dof[r]}; expected {expected[r]}")
    index = SceneIndex(
        qpos=qpos,
        dof=dof,
        actuator={r: np.array([model.actuator(f"{r}/motor{i + 1}").id for i in range(N_JOINTS)]) for r in ARMS},
        tcp_body={r: model.body(f"{r}/tcp").id for r in ARMS},
        flange_body={r: model.body(f"{r}/flange").id for r in ARMS},
        eraser_geom=model.geom("follower/eraser_pad").id,
        board_geom=model.geom("board").id,
        contact_sensor_adr=int(model.sensor_adr[model.sensor("eraser_contact").id]),
        ink_geoms={k: np.array([[model.geom(nm).id for nm in row] for row in v]) for k, v in ink_names.items()},
        ink_cells_uv=ink_uv,
        cameras={c.name: _camera_id(model, c.name) for c in cameras},
        armature=model.dof_armature[:14].copy(),
    )
    return model, index
