"""Hand models: one MJCF from MuJoCo Menagerie plus one metadata file per hand.

``load_hand(name)`` resolves the MJCF through the ``mujoco-menagerie`` package, compiles it with
a free root (the MJCF world frame, see :mod:`optigrasp.mjcf`), and reads the metadata file
``assets/hands/<name>.json``: the joints' closing directions, the open posture, the pregrasp and
squeeze rules, joint couplings and the contact candidate points.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib

import mujoco
import numpy as np

from optigrasp import assets
from optigrasp.collision import HandGeom, hand_geoms
from optigrasp.errors import InvalidGrasp, InvalidHandMetadata, UnknownBody, UnknownHand
from optigrasp.kinematics.tree import KinematicTree
from optigrasp.mjcf import ROOT_BODY, hand_spec_with_free_root, resolve_menagerie_xml

__all__ = ["HandModel", "Actuator", "Coupling", "ContactCandidates", "Taxonomy", "Finger", "load_hand", "known_hands", "metadata_path", "DEFAULT_HAND"]

DEFAULT_HAND = "allegro"
_HANDS_DIR = assets.path("hands")


def known_hands() -> list[str]:
    """Names of the hands that have a metadata file under assets/hands."""
    return sorted(p.stem for p in _HANDS_DIR.glob("*.json"))


def metadata_path(name: str) -> pathlib.Path:
    """Path of the metadata file of hand ``name``."""
    if name not in known_hands():
        raise UnknownHand(name, known_hands())
    return _HANDS_DIR / f"{name}.json"


@dataclasses.dataclass(frozen=True)
class Actuator:
    """A position actuator and the joints it drives: target = Σ coef_i · θ_joint_i."""

    name: str
    joints: tuple[int, ...]
    coefs: tuple[float, ...]


@dataclasses.dataclass(frozen=True)
class Coupling:
    """θ[follower] = ratio · θ[leader] (e.g. Shadow's tendon-coupled distal joints)."""

    follower: int
    leader: int
    ratio: float


@dataclasses.dataclass(frozen=True)
class ContactCandidates:
    """Contact candidate points on the palmar surfaces, fixed in their bodies.

    Attributes:
        body: (N,) tree index of each point's body.
        pos: (N, 3) position in the body frame, m.
        normal: (N, 3) outward unit surface normal in the body frame.
        link: (N,) name of the body of each point.
    """

    body: np.ndarray
    pos: np.ndarray
    normal: np.ndarray
    link: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.body)


@dataclasses.dataclass(frozen=True)
class Taxonomy:
    """A grasp type as a joint synergy: each finger closes along start → end (rad, all joints)."""

    name: str
    description: str
    start: np.ndarray
    end: np.ndarray
    aim_bodies: tuple[int, ...] = ()  # bodies whose contact points, at ``end``, the sampler aims at the object (default: the palm's)
    aim_depth_m: float = 0.0  # how far inside the object's surface that aim point goes, m


@dataclasses.dataclass(frozen=True)
class Finger:
    """A finger: the subtree of one child of the palm (bodies, joints and collision geoms)."""

    name: str
    bodies: tuple[int, ...]
    joints: tuple[int, ...]
    geoms: tuple[int, ...]


class HandModel:
    """A multi-finger hand: kinematics, collision geometry and grasp conventions.

    The compiled MuJoCo model (with the hand under a free root body) is the source of truth for
    joint order, limits and geometry; every kinematics backend is built from it.
    """

    def __init__(self, name: str, metadata: dict, xml_path: pathlib.Path):
        self.name = name
        self.metadata = metadata
        self.xml_path = pathlib.Path(xml_path)
        self.mjmodel = self.spec().compile()
        root = mujoco.mj_name2id(self.mjmodel, mujoco.mjtObj.mjOBJ_BODY, ROOT_BODY)
        self.tree = KinematicTree.from_mjmodel(self.mjmodel, root)
        self._body_ids = {mujoco.mj_name2id(self.mjmodel, mujoco.mjtObj.mjOBJ_BODY, n): i for i, n in enumerate(self.tree.body_names)}
        m = self.mjmodel
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in self.joint_names]
        lo, hi = m.jnt_range[jids, 0].copy(), m.jnt_range[jids, 1].copy()
        unlimited = m.jnt_limited[jids] == 0
        lo[unlimited], hi[unlimited] = -np.pi, np.pi
        self.joint_lower, self.joint_upper = lo, hi
        for arr in (self.joint_lower, self.joint_upper):
            arr.setflags(write=False)
        self.actuators = self._read_actuators()
        self.geoms: list[HandGeom] = hand_geoms(m, self._body_ids)
        self._geom_in_body = (np.array([g.body for g in self.geoms], dtype=int), np.stack([g.pose_in_body() for g in self.geoms]))
        self._read_metadata()

    # ------------------------------------------------------------------ construction

    def spec(self) -> mujoco.MjSpec:
        """A fresh, editable MjSpec of the hand under its free root body (for building scenes)."""
        return hand_spec_with_free_root(self.xml_path)

    def _read_actuators(self) -> tuple[Actuator, ...]:
        m = self.mjmodel
        joint_index = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n): i for i, n in enumerate(self.joint_names)}
        out = []
        for a in range(m.nu):
            trn = m.actuator_trnid[a, 0]
            if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
                out.append(Actuator(m.actuator(a).name, (joint_index[trn],), (1.0,)))
            elif m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_TENDON:
                adr, num = m.tendon_adr[trn], m.tendon_num[trn]
                wraps = range(adr, adr + num)
                if any(m.wrap_type[w] != mujoco.mjtWrap.mjWRAP_JOINT for w in wraps):
                    raise InvalidHandMetadata(f"actuator {m.actuator(a).name!r} drives a spatial tendon")
                out.append(
                    Actuator(
                        m.actuator(a).name,
                        tuple(joint_index[int(m.wrap_objid[w])] for w in wraps),
                        tuple(float(m.wrap_prm[w]) for w in wraps),
                    )
                )
            else:
                raise InvalidHandMetadata(f"actuator {m.actuator(a).name!r} has an unsupported transmission")
        return tuple(out)

    def _read_metadata(self) -> None:
        md = self.metadata
        try:
            names = list(self.joint_names)

            def per_joint(key: str) -> np.ndarray:
                table = md[key]
                missing = sorted(set(names) - set(table))
                extra = sorted(set(table) - set(names))
                if missing or extra:
                    raise InvalidHandMetadata(
                        f"{self.name}: {key!r} must name exactly the joints {names}; missing {missing}, unknown {extra}"
                    )
                return np.array([float(table[n]) for n in names])

            self.closing = per_joint("closing")
            self.open_posture = np.clip(per_joint("open_posture"), self.joint_lower, self.joint_upper)
            self.palm_body = self.tree.body_index(md["palm"]["body"])
            normal = np.asarray(md["palm"]["normal"], dtype=float)
            self.palm_normal = normal / np.linalg.norm(normal)
            self.fingertips = tuple(self.tree.body_index(b) for b in md["fingertips"])
            self.pregrasp_open = float(md["pregrasp"]["open_rad"])
            self.pregrasp_backoff = float(md["pregrasp"]["backoff_m"])
            self.squeeze_delta = float(md["squeeze"]["delta_rad"])
            self.couplings = tuple(
                Coupling(names.index(c["follower"]), names.index(c["leader"]), float(c["ratio"]))
                for c in md.get("couplings", [])
            )
            cp = md.get("contact_points", {}).get("points", [])
            self.contact_candidates = ContactCandidates(
                body=np.array([self.tree.body_index(p["body"]) for p in cp], dtype=int),
                pos=np.array([p["pos"] for p in cp], dtype=float).reshape(-1, 3),
                normal=np.array([p["normal"] for p in cp], dtype=float).reshape(-1, 3),
                link=tuple(p["body"] for p in cp),
            )
            taxonomies = []
            for tname, t in md.get("taxonomies", {}).items():
                for key in ("start", "end"):
                    missing = sorted(set(names) - set(t[key]))
                    if missing:
                        raise InvalidHandMetadata(f"{self.name}: taxonomy {tname!r} {key} lacks joints {missing}")
                start = np.clip([float(t["start"][n]) for n in names], self.joint_lower, self.joint_upper)
                end = np.clip([float(t["end"][n]) for n in names], self.joint_lower, self.joint_upper)
                aim = t.get("aim", {})
                try:
                    aim_bodies = tuple(self.tree.body_index(b) for b in aim.get("bodies", []))
                except UnknownBody as e:
                    raise InvalidHandMetadata(f"{self.name}: taxonomy {tname!r} aims at an unknown body ({e})") from None
                taxonomies.append(Taxonomy(tname, t.get("description", ""), start, end, aim_bodies, float(aim.get("depth_m", 0.0))))
            self.taxonomies = tuple(taxonomies)
        except KeyError as e:
            raise InvalidHandMetadata(f"{self.name}: metadata lacks {e}") from None
        except ValueError as e:
            raise InvalidHandMetadata(f"{self.name}: {e}") from None
        for arr in (self.closing, self.open_posture, self.palm_normal):
            arr.setflags(write=False)

    @functools.cached_property
    def fingers(self) -> tuple[Finger, ...]:
        """The palm's child subtrees, each with its bodies, joints and collision geoms."""
        tree = self.tree
        out = []
        for root in (b for b in range(tree.n_bodies) if tree.parent[b] == self.palm_body):
            bodies = [root]
            for b in range(root + 1, tree.n_bodies):
                if tree.parent[b] in bodies:
                    bodies.append(b)
            joints = tuple(int(tree.joint[b]) for b in bodies if tree.joint[b] >= 0)
            geoms = tuple(i for i, g in enumerate(self.geoms) if g.body in bodies)
            out.append(Finger(tree.body_names[root], tuple(bodies), joints, geoms))
        return tuple(out)

    # ------------------------------------------------------------------ basic facts

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.tree.joint_names

    @property
    def n_joints(self) -> int:
        return self.tree.n_joints

    @property
    def body_names(self) -> tuple[str, ...]:
        return self.tree.body_names

    def summary(self) -> str:
        """A few lines describing the hand: joints, actuators, geometry, contact points."""
        coupled = ", ".join(f"{self.joint_names[c.follower]}={c.ratio:g}·{self.joint_names[c.leader]}" for c in self.couplings)
        kinds = {}
        for g in self.geoms:
            kinds[g.kind] = kinds.get(g.kind, 0) + 1
        return "\n".join(
            [
                f"hand {self.name}: {self.metadata.get('description', '')}",
                f"  model      {self.xml_path}",
                f"  joints     {self.n_joints} ({', '.join(self.joint_names)})",
                f"  actuators  {len(self.actuators)}" + (f"; coupled: {coupled}" if coupled else ""),
                f"  bodies     {len(self.body_names)}; collision geoms {len(self.geoms)} "
                + "(" + ", ".join(f"{v} {k}" for k, v in sorted(kinds.items())) + ")",
                f"  contacts   {len(self.contact_candidates)} candidate points on "
                f"{len(set(self.contact_candidates.link))} links",
            ]
        )

    # ------------------------------------------------------------------ input checks

    def check_grasp(self, wrist_pos, wrist_quat, joints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validated float arrays (3,), (4,) unit wxyz, (n,) of one grasp; raises InvalidGrasp."""
        t = np.asarray(wrist_pos, dtype=float)
        q = np.asarray(wrist_quat, dtype=float)
        th = np.asarray(joints, dtype=float)
        if t.shape != (3,) or q.shape != (4,) or th.shape != (self.n_joints,):
            raise InvalidGrasp(
                f"{self.name}: expected wrist_pos (3,), wrist_quat (4,) wxyz, joints ({self.n_joints},); "
                f"got {t.shape}, {q.shape}, {th.shape}"
            )
        if not (np.isfinite(t).all() and np.isfinite(q).all() and np.isfinite(th).all()):
            raise InvalidGrasp("grasp contains NaN or inf")
        nq = np.linalg.norm(q)
        if abs(nq - 1.0) > 1e-3:
            raise InvalidGrasp(f"wrist_quat must be a unit quaternion (wxyz); its norm is {nq:.6g}")
        return t, q / nq, th

    # ------------------------------------------------------------------ kinematics

    @functools.cached_property
    def _pinocchio(self):
        from optigrasp.kinematics.pinocchio_fk import PinocchioKinematics

        return PinocchioKinematics(self.tree)

    @property
    def pinocchio_model(self):
        """The Pinocchio model (free-flyer root = wrist) built from the MuJoCo model."""
        return self._pinocchio.model

    def body_poses(self, wrist_pos, wrist_quat, joints) -> np.ndarray:
        """(nb, 4, 4) poses of all bodies, in the order of ``body_names``, in the object frame."""
        t, q, th = self.check_grasp(wrist_pos, wrist_quat, joints)
        return self._pinocchio.body_poses(t, q, th)

    def forward_kinematics(self, wrist_pos, wrist_quat, joints) -> dict[str, np.ndarray]:
        """Pose of every body as a 4×4 matrix in the object frame, keyed by body name.

        Args:
            wrist_pos: (3,) position of the hand MJCF's world frame, m.
            wrist_quat: (4,) its orientation, wxyz.
            joints: (n,) joint angles in MuJoCo's order, rad.
        """
        return dict(zip(self.body_names, self.body_poses(wrist_pos, wrist_quat, joints)))

    def contact_points(self, wrist_pos, wrist_quat, joints, with_normals: bool = False):
        """(N, 3) contact candidate points in the object frame (and (N, 3) normals if asked)."""
        T = self.body_poses(wrist_pos, wrist_quat, joints)[self.contact_candidates.body]
        pts = np.einsum("nij,nj->ni", T[:, :3, :3], self.contact_candidates.pos) + T[:, :3, 3]
        if not with_normals:
            return pts
        return pts, np.einsum("nij,nj->ni", T[:, :3, :3], self.contact_candidates.normal)

    def geom_poses(self, wrist_pos, wrist_quat, joints) -> np.ndarray:
        """(G, 4, 4) object-frame poses of the collision geoms, in the order of ``geoms``."""
        return self.geom_poses_of(self.body_poses(wrist_pos, wrist_quat, joints))

    def geom_poses_of(self, body_poses: np.ndarray) -> np.ndarray:
        """(G, 4, 4) poses of the collision geoms given the (nb, 4, 4) poses of the bodies."""
        body, local = self._geom_in_body
        return body_poses[body] @ local

    def casadi_contact_points(self):
        """CasADi Function (wrist_pos, wrist_quat, joints) -> (N, 3) contact candidate points."""
        from optigrasp.kinematics.casadi_fk import points_function

        c = self.contact_candidates
        return points_function(self.tree, c.body, c.pos, name=f"{self.name}_contact_points")

    def torch_kinematics(self):
        """A ``TorchKinematics`` module of this hand (needs torch)."""
        from optigrasp.prior.kinematics import TorchKinematics

        return TorchKinematics(self.tree)

    # ------------------------------------------------------------------ grasp conventions

    def clip_joints(self, joints: np.ndarray) -> np.ndarray:
        """Joints clipped to their limits, couplings enforced (followers set from leaders)."""
        th = np.clip(np.asarray(joints, dtype=float), self.joint_lower, self.joint_upper)
        for c in self.couplings:
            th[..., c.follower] = np.clip(
                c.ratio * th[..., c.leader], self.joint_lower[c.follower], self.joint_upper[c.follower]
            )
        return th

    def squeeze_joints(self, joints: np.ndarray) -> np.ndarray:
        """The squeeze posture: every closing joint flexed further by ``squeeze_delta``, clipped."""
        return self.clip_joints(np.asarray(joints, dtype=float) + self.squeeze_delta * self.closing)

    def pregrasp_joints(self, joints: np.ndarray, opening: float | None = None) -> np.ndarray:
        """The pregrasp posture: closing joints opened by up to ``opening`` rad (default
        ``pregrasp_open``) toward the open posture."""
        th = np.asarray(joints, dtype=float)
        opening = self.pregrasp_open if opening is None else opening
        step = np.clip(self.open_posture - th, -opening, opening)
        return self.clip_joints(th + np.where(self.closing != 0, step, 0.0))

    def palm_normal_world(self, wrist_pos, wrist_quat, joints) -> np.ndarray:
        """Unit palm normal (pointing out of the palm, toward a grasped object) in the object frame."""
        T = self.body_poses(wrist_pos, wrist_quat, joints)[self.palm_body]
        return T[:3, :3] @ self.palm_normal

    @functools.cached_property
    def _palm_normal_in_root(self):
        """The palm normal in the root (MJCF world) frame when no joint moves the palm, else None."""
        b = self.palm_body
        while b >= 0:
            if self.tree.joint[b] >= 0:
                return None
            b = self.tree.parent[b]
        T = self.body_poses(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(self.n_joints))[self.palm_body]
        return T[:3, :3] @ self.palm_normal

    def pregrasps(self, wrist_pos, wrist_quat, joints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`pregrasp` of K grasps at once: (K, 3), (K, 4), (K, n)."""
        from optigrasp.rotations import quat_to_matrix

        t, q, th = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (wrist_pos, wrist_quat, joints))
        n_root = self._palm_normal_in_root
        if n_root is None or len(t) == 0:
            pre = [self.pregrasp(*g) for g in zip(t, q, th)]
            return (np.array([p[0] for p in pre]).reshape(-1, 3), np.array([p[1] for p in pre]).reshape(-1, 4),
                    np.array([p[2] for p in pre]).reshape(-1, self.n_joints))
        for g in zip(t, q, th):
            self.check_grasp(*g)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        normals = quat_to_matrix(q) @ n_root
        return t - self.pregrasp_backoff * normals, q.copy(), self.pregrasp_joints(th)

    def pregrasp(self, wrist_pos, wrist_quat, joints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pregrasp (wrist_pos, wrist_quat, joints): fingers opened, wrist backed off along −palm normal."""
        t, q, th = self.check_grasp(wrist_pos, wrist_quat, joints)
        n = self.palm_normal_world(t, q, th)
        return t - self.pregrasp_backoff * n, q.copy(), self.pregrasp_joints(th)

    def joints_to_ctrl(self, joints: np.ndarray) -> np.ndarray:
        """Actuator targets (…, n_actuators) that hold ``joints`` (…, n)."""
        th = np.asarray(joints, dtype=float)
        return np.stack([sum(c * th[..., j] for j, c in zip(a.joints, a.coefs)) for a in self.actuators], axis=-1)


@functools.lru_cache(maxsize=8)
def _load(name: str, xml_path: pathlib.Path) -> HandModel:
    metadata = json.loads(metadata_path(name).read_text())
    return HandModel(name, metadata, xml_path)


def load_hand(name: str = DEFAULT_HAND) -> HandModel:
    """The hand called ``name`` (``allegro``, ``leap`` or ``shadow``; see :func:`known_hands`).

    Raises:
        UnknownHand: the name has no metadata file; the message lists the known hands.
        HandModelUnavailable: its MJCF cannot be resolved (no internet and no MENAGERIE_ROOT).
    """
    if not isinstance(name, str) or name not in known_hands():
        raise UnknownHand(str(name), known_hands())
    metadata = json.loads(metadata_path(name).read_text())
    try:
        robot, entry = metadata["menagerie"]["robot"], metadata["menagerie"]["entry"]
    except KeyError as e:
        raise InvalidHandMetadata(f"{name}: metadata lacks menagerie.{e.args[0]}") from None
    return _load(name, resolve_menagerie_xml(robot, entry))
