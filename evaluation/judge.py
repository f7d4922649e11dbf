"""The judge: MuJoCo replay of grasps and the metrics of the field (docs/protocol.md §1–2).

``judge(hand, obj, grasps, config)`` runs, for every grasp:

1. the **initial penetration check**: at the pregrasp posture, a hand–object or hand–hand
   contact deeper than ``max_initial_penetration_m`` fails the grasp without simulation;
2. the **simulated test** of the chosen setting:
   - ``fc`` (DexGraspBench's force-closure test, gravity off): for each of the six world
     directions ±x, ±y, ±z, reset to pregrasp, move to grasp and then to squeeze (two linear
     stages of ``interp_steps`` × ``physics_steps_per_interp`` steps; wrist slerped), push the
     object with ``force_over_mass`` × mass newtons, hold for ``hold_chunks`` ×
     ``physics_steps_per_chunk`` steps and stop early once it fails. Success: after all six
     trials the object moved less than ``max_translation_m`` and turned less than
     ``max_rotation_deg`` from its initial pose;
   - ``seed`` (DVGG's annotation test): grasp and squeeze with gravity off, then gravity on
     (world −z) while the hand holds, then the wrist shakes along x, y, z; success if the
     object's pose relative to the hand changed less than ``seed_max_translation_m`` and
     ``seed_max_rotation_deg``;
3. the **static metrics** at the grasp posture: penetration depth (coal signed distance of
   hand geoms against the object's convex pieces, and MuJoCo's contact distance), penetration
   volume (object voxels at each pitch inside hand geoms), self penetration, ε (Q1) over
   contacts within ``contact_distance_m`` (one per hand link, cones at ``q1_friction_scale`` ×
   μ with ``q1_cone_edges`` edges), and the number of hand links within ``contact_distance_m``.

Every constant is a field of :class:`JudgeConfig`, recorded with every result.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import time

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from optigrasp.checks import check_grasps, check_workers, work_chunks, worker_ignores_interrupt
from optigrasp.collision import IDENTITY, signed_distance
from optigrasp.errors import InvalidConfig
from optigrasp.grasps import GraspSet, atomic_write_npz
from optigrasp.provenance import provenance
from optigrasp.rotations import quat_multiply, wxyz_to_xyzw, xyzw_to_wxyz

from optigrasp.evaluation.metrics import epsilon_q1, object_voxels, penetration_volume
from optigrasp.evaluation.scene import GraspScene

__all__ = ["JudgeConfig", "JudgeResult", "Judge", "judge", "verdicts", "SETTINGS"]

log = logging.getLogger(__name__)
SETTINGS = ("fc", "seed")
FORCE_DIRECTIONS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=float)


@dataclasses.dataclass(frozen=True)
class JudgeConfig:
    """Constants of the judge (defaults: docs/protocol.md, after DexGraspBench's main branch).

    Physics: ``timestep`` s; ``friction`` (sliding, torsional); ``condim``; ``impratio``;
    ``noslip_iterations``; ``hand_solref`` (s, damping ratio); ``hand_solimp``; ``actuator_kp``
    N·m/rad; ``object_mass_kg``; ``gravity`` m/s² (seed setting only).
    Motion: ``interp_steps`` waypoints per stage, ``physics_steps_per_interp`` steps each.
    fc test: ``force_over_mass`` N/kg; ``hold_chunks`` × ``physics_steps_per_chunk`` steps;
    ``max_translation_m``; ``max_rotation_deg``. ``settle_m`` (0: off, the protocol): a push also
    ends, as held, once the object has moved less than ``settle_m`` and turned less than
    ``settle_deg`` during each of ``settle_chunks`` chunks in a row — a shortcut for a planner's
    own verification (:func:`verdicts` with it on is not the protocol's verdict; its agreement
    with the protocol is measured in docs/judge.md). ``abort_beyond`` (0: off, the protocol): the
    fc test also fails a grasp as soon as the approach has moved the object beyond this multiple
    of ``max_translation_m`` or of ``max_rotation_deg`` (checked at every waypoint), without
    squeezing on and pushing — the same kind of shortcut.
    seed test: ``seed_settle_steps``; ``seed_shake_amplitude_m`` and ``seed_shake_hz`` of a
    one-period sinusoid per axis; ``seed_max_translation_m``; ``seed_max_rotation_deg``.
    Checks and metrics: ``max_initial_penetration_m``; ``contact_distance_m``;
    ``q1_friction_scale``; ``q1_cone_edges``; ``voxel_pitches_m``.
    """

    setting: str = "fc"
    timestep: float = 0.004
    friction: tuple[float, float] = (0.6, 0.02)
    condim: int = 4
    impratio: float = 10.0
    noslip_iterations: int = 2
    hand_solref: tuple[float, float] = (0.005, 1.0)
    hand_solimp: tuple[float, float, float] = (0.5, 0.99, 0.0001)
    actuator_kp: float = 5.0
    object_mass_kg: float = 0.1
    gravity: float = 9.81
    interp_steps: int = 10
    physics_steps_per_interp: int = 10
    force_over_mass: float = 10.0
    hold_chunks: int = 10
    physics_steps_per_chunk: int = 50
    max_translation_m: float = 0.05
    max_rotation_deg: float = 15.0
    settle_m: float = 0.0
    settle_deg: float = 0.0
    settle_chunks: int = 2
    abort_beyond: float = 0.0
    seed_settle_steps: int = 125
    seed_shake_amplitude_m: float = 0.02
    seed_shake_hz: float = 2.0
    seed_max_translation_m: float = 0.03
    seed_max_rotation_deg: float = 15.0
    max_initial_penetration_m: float = 0.01
    contact_distance_m: float = 0.002
    q1_friction_scale: float = 0.5
    q1_cone_edges: int = 8
    voxel_pitches_m: tuple[float, ...] = (0.002, 0.005)

    def __post_init__(self):
        if self.setting not in SETTINGS:
            raise InvalidConfig(f"unknown judge setting {self.setting!r}; settings: {', '.join(SETTINGS)}")
        positive = ("timestep", "actuator_kp", "object_mass_kg", "max_translation_m", "max_rotation_deg", "contact_distance_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InvalidConfig(f"{name} must be > 0; got {getattr(self, name)}")
        if not (self.abort_beyond == 0 or self.abort_beyond >= 1):
            raise InvalidConfig(f"abort_beyond must be 0 (off) or >= 1; got {self.abort_beyond}")
        if not (self.settle_m >= 0 and self.settle_deg >= 0):
            raise InvalidConfig(f"settle_m and settle_deg must be >= 0; got {self.settle_m}, {self.settle_deg}")
        for name in ("interp_steps", "physics_steps_per_interp", "hold_chunks", "physics_steps_per_chunk", "q1_cone_edges", "settle_chunks"):
            if int(getattr(self, name)) < 1:
                raise InvalidConfig(f"{name} must be >= 1")
        if not self.voxel_pitches_m or min(self.voxel_pitches_m) <= 0:
            raise InvalidConfig("voxel_pitches_m must be positive pitches")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_PER_GRASP = (
    "success",
    "failure",
    "object_translation_m",
    "object_rotation_deg",
    "penetration_depth_mm",
    "penetration_depth_mujoco_mm",
    "self_penetration_mm",
    "epsilon",
    "contact_count",
    "epsilon_squeezed",
    "contact_count_squeezed",
    "seconds_simulation",
    "seconds_metrics",
)


@dataclasses.dataclass(frozen=True)
class JudgeResult:
    """Per-grasp verdicts and metrics (arrays of length K), the config and provenance.

    ``failure`` is ``""`` for a success, else ``initial_penetration``, ``dropped`` (fc: the
    object moved or turned beyond the thresholds), ``slipped`` (seed) or ``unstable`` (the
    simulation diverged). ``penetration_volume_cm3``
    is (K, len(voxel_pitches_m)). ``epsilon`` and ``contact_count`` are measured at the grasp
    posture as given; ``epsilon_squeezed`` and ``contact_count_squeezed`` at the squeezed
    posture the simulation reached (after pregrasp → grasp → squeeze, before the first push;
    NaN when the grasp was not simulated). Refined grasps stop short of contact by design, so
    for them the squeezed figures are the ones that describe the grip.
    """

    success: np.ndarray
    failure: np.ndarray
    object_translation_m: np.ndarray
    object_rotation_deg: np.ndarray
    penetration_depth_mm: np.ndarray
    penetration_depth_mujoco_mm: np.ndarray
    penetration_volume_cm3: np.ndarray
    self_penetration_mm: np.ndarray
    epsilon: np.ndarray
    contact_count: np.ndarray
    epsilon_squeezed: np.ndarray
    contact_count_squeezed: np.ndarray
    seconds_simulation: np.ndarray
    seconds_metrics: np.ndarray
    config: JudgeConfig
    meta: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.success)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.success)) if len(self) else 0.0

    def summary(self) -> dict:
        """Aggregates over the grasps (the CLI's JSON line)."""
        k = len(self)

        def stat(fn, arr):
            return float(fn(arr)) if k else 0.0

        pitches = self.config.voxel_pitches_m
        out = {
            "n_grasps": k,
            "setting": self.config.setting,
            "success_rate": self.success_rate,
            "penetration_depth_mm_max": stat(np.max, self.penetration_depth_mm),
            "penetration_depth_mm_mean": stat(np.mean, self.penetration_depth_mm),
            "penetration_depth_mujoco_mm_max": stat(np.max, self.penetration_depth_mujoco_mm),
            "penetration_volume_cm3_mean": stat(np.mean, self.penetration_volume_cm3[:, 0]) if k else 0.0,
            "self_penetration_mm_max": stat(np.max, self.self_penetration_mm),
            "epsilon_mean": stat(np.mean, self.epsilon),
            "epsilon_squeezed_mean": float(np.nanmean(self.epsilon_squeezed)) if np.isfinite(self.epsilon_squeezed).any() else 0.0,
            "contact_count_squeezed_mean": float(np.nanmean(self.contact_count_squeezed)) if np.isfinite(self.contact_count_squeezed).any() else 0.0,
            "contact_count_mean": stat(np.mean, self.contact_count),
            "seconds_per_grasp": stat(np.mean, self.seconds_simulation + self.seconds_metrics),
            "seconds_simulation_per_grasp": stat(np.mean, self.seconds_simulation),
            "seconds_metrics_per_grasp": stat(np.mean, self.seconds_metrics),
        }
        for j, p in enumerate(pitches):
            out[f"penetration_volume_cm3_mean_pitch{p * 1000:g}mm"] = stat(np.mean, self.penetration_volume_cm3[:, j]) if k else 0.0
        return out

    def save(self, path) -> None:
        """Per-grasp results as .npz (no pickle); config, provenance and summary in ``meta`` JSON."""
        arrays = {name: np.asarray(getattr(self, name)) for name in _PER_GRASP}
        arrays["failure"] = np.asarray(self.failure, dtype=str)
        arrays["penetration_volume_cm3"] = self.penetration_volume_cm3
        arrays["meta"] = np.array(json.dumps({"config": self.config.to_dict(), "summary": self.summary(), **self.meta}, sort_keys=True))
        return atomic_write_npz(path, arrays)

    @classmethod
    def concatenate(cls, parts: list["JudgeResult"], config: JudgeConfig, meta: dict | None = None) -> "JudgeResult":
        fields = {name: np.concatenate([getattr(p, name) for p in parts]) for name in _PER_GRASP}
        fields["penetration_volume_cm3"] = np.concatenate([p.penetration_volume_cm3 for p in parts]).reshape(-1, len(config.voxel_pitches_m))
        return cls(config=config, meta=dict(meta or {}), **fields)


def link_contacts(contacts, distance: float) -> tuple[list, list]:
    """One contact point and unit normal per hand link for ε: the mean of the link's contacts
    within ``distance`` (``contacts``: (link, distance, point, normal) tuples). A link whose
    normals cancel (pinching a thin part from both sides) keeps each contact instead."""
    points, normals = [], []
    for link in sorted({c[0] for c in contacts}):
        mine = [c for c in contacts if c[0] == link and abs(c[1]) < distance]
        if not mine:
            continue
        n = np.mean([c[3] for c in mine], axis=0)
        if np.linalg.norm(n) > 1e-6:
            points.append(np.mean([c[2] for c in mine], axis=0))
            normals.append(n / np.linalg.norm(n))
        else:
            points.extend(np.asarray(c[2]) for c in mine)
            normals.extend(np.asarray(c[3]) / np.linalg.norm(c[3]) for c in mine)
    return points, normals


def _delta(pose_a: np.ndarray, pose_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (deg) from pose a to pose b, both (7,) pos + wxyz."""
    dt = float(np.linalg.norm(pose_b[:3] - pose_a[:3]))
    qa, qb = pose_a[3:] / np.linalg.norm(pose_a[3:]), pose_b[3:] / np.linalg.norm(pose_b[3:])
    w = abs(float(np.dot(qa, qb)))  # |cos(angle/2)|, the short way round
    return dt, float(np.degrees(2 * np.arccos(min(1.0, w))))


_AT_REST = np.array([0, 0, 0, 1.0, 0, 0, 0])  # the object's pose at reset
_AT_REST.flags.writeable = False


class _Moved(Exception):
    """The approach moved the object too far (``JudgeConfig.abort_beyond``)."""

    def __init__(self, translation: float, rotation: float):
        super().__init__(translation, rotation)
        self.translation, self.rotation = translation, rotation


class _Unstable(Exception):
    """The simulation diverged (MuJoCo reset it for bad accelerations, or its state is not finite)."""


def _log_mujoco_warning(message: str) -> None:
    log.debug("MuJoCo: %s", message)


def quiet_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to ``logging`` instead of stdout and ``MUJOCO_LOG.TXT`` in the working folder.

    MuJoCo's warning handler is process-wide: a handler the user installed is kept.
    """
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_log_mujoco_warning)


class Judge:
    """The judge of one hand and one object; build it once, call it on many grasp sets.

    A grasp whose simulation diverges (MuJoCo flags bad accelerations and resets the state, or
    the state stops being finite) fails with the reason ``unstable``.
    """

    def __init__(self, hand, obj, config: JudgeConfig | None = None):
        quiet_mujoco_warnings()
        self.hand, self.obj = hand, obj
        self.config = config or JudgeConfig()
        self.scene = GraspScene(hand, obj, self.config, gravity=False)
        self._object_margin = self.scene.geom_is_object.copy()
        self._voxels = {}

    # ------------------------------------------------------------------ motion

    def _interp(self, pose1, pose2, ctrl1, ctrl2, watch: bool = False) -> None:
        """Mocap and controls along a line from (pose1, ctrl1) to (pose2, ctrl2); ``watch``:
        raise :class:`_Moved` at the first waypoint where the object is beyond
        ``abort_beyond`` times the fc limits."""
        s = self.scene
        cfg = self.config
        n = cfg.interp_steps
        alphas = np.linspace(0, 1, n + 1)[1:]
        slerp = Slerp([0, 1], Rotation.from_quat(wxyz_to_xyzw(np.stack([pose1[3:], pose2[3:]]))))
        quats = xyzw_to_wxyz(slerp(alphas).as_quat())
        for a, q in zip(alphas, quats):
            s.data.mocap_pos[s.mocap_id] = (1 - a) * pose1[:3] + a * pose2[:3]
            s.data.mocap_quat[s.mocap_id] = q
            s.data.ctrl[:] = (1 - a) * ctrl1 + a * ctrl2
            # no mj_forward first: mj_step computes the same forward pass from the new targets
            # (the same states bit for bit, measured on the calibration grasps)
            mujoco.mj_step(s.model, s.data, nstep=cfg.physics_steps_per_interp)
            if watch:
                dt, da = _delta(_AT_REST, s.object_pose())
                if not (dt < cfg.abort_beyond * cfg.max_translation_m and da < cfg.abort_beyond * cfg.max_rotation_deg):
                    self._check_stable()  # a diverged simulation fails as unstable, as without the watch
                    raise _Moved(dt, da)

    def _check_stable(self) -> None:
        d = self.scene.data
        if d.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)].number > 0 or not np.isfinite(d.qpos).all():
            raise _Unstable

    def _set_gravity(self, on: bool) -> None:
        opt = self.scene.model.opt
        if on:
            opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
            opt.gravity[:] = [0.0, 0.0, -self.config.gravity]
        else:
            opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)

    def _approach(self, grasps: GraspSet, i: int, watch: bool = False) -> None:
        """Reset to pregrasp, then pregrasp → grasp → squeeze (two stages); ``watch``: see
        :meth:`_interp`."""
        h = self.hand
        pre = np.concatenate([grasps.pregrasp_wrist_pos[i], grasps.pregrasp_wrist_quat[i]])
        grasp = np.concatenate([grasps.wrist_pos[i], grasps.wrist_quat[i]])
        self.scene.reset(grasps.pregrasp_wrist_pos[i], grasps.pregrasp_wrist_quat[i], grasps.pregrasp_joints[i])
        c_pre, c_grasp, c_squeeze = (h.joints_to_ctrl(x) for x in (grasps.pregrasp_joints[i], grasps.joints[i], grasps.squeeze_joints[i]))
        self._interp(pre, grasp, c_pre, c_grasp, watch)
        self._interp(grasp, grasp, c_grasp, c_squeeze, watch)
        self._check_stable()

    def _initial_penetration(self, grasps: GraspSet, i: int) -> bool:
        s = self.scene
        s.reset(grasps.pregrasp_wrist_pos[i], grasps.pregrasp_wrist_quat[i], grasps.pregrasp_joints[i])
        ho = min((c[1] for c in s.hand_object_contacts()), default=0.0)
        hh = s.hand_hand_min_distance()
        return min(ho, hh) < -self.config.max_initial_penetration_m

    def _fc_test(self, grasps: GraspSet, i: int, measure: bool = True) -> tuple[bool, float, float]:
        s, cfg = self.scene, self.config
        mass = float(s.model.body_mass[s.object_body])
        initial = _AT_REST
        worst = (0.0, 0.0)
        self._set_gravity(False)
        # The protocol replays the approach before every push, from a reset: that motion is the
        # same every time, so it runs once and its end state (MuJoCo's whole integration state:
        # positions, velocities, warm start, controls, mocap, applied forces) is restored before
        # each push, which gives the replay's result bit for bit at a sixth of the approach cost.
        try:
            self._approach(grasps, i, watch=cfg.abort_beyond > 0)
        except _Moved as moved:
            return False, moved.translation, moved.rotation
        if measure:
            self._squeezed()
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        approached = np.empty(mujoco.mj_stateSize(s.model, spec))
        mujoco.mj_getState(s.model, s.data, approached, spec)
        for k, direction in enumerate(FORCE_DIRECTIONS):
            if k:
                mujoco.mj_setState(s.model, s.data, approached, spec)
            s.data.xfrc_applied[s.object_body, :3] = cfg.force_over_mass * mass * direction
            ok, quiet, before = True, 0, initial
            for _ in range(cfg.hold_chunks):
                mujoco.mj_step(s.model, s.data, nstep=cfg.physics_steps_per_chunk)
                self._check_stable()
                pose = s.object_pose()
                dt, da = _delta(initial, pose)
                ok = dt < cfg.max_translation_m and da < cfg.max_rotation_deg
                if not ok:
                    break
                if cfg.settle_m > 0:
                    mt, ma = _delta(before, pose)
                    quiet = quiet + 1 if mt < cfg.settle_m and ma < cfg.settle_deg else 0
                    if quiet >= cfg.settle_chunks:
                        break
                    before = pose
            worst = (max(worst[0], dt), max(worst[1], da))
            s.data.xfrc_applied[s.object_body] = 0.0
            if not ok:
                return False, dt, da
        return True, worst[0], worst[1]

    def _object_in_hand(self) -> np.ndarray:
        s = self.scene
        root_pos = s.data.xpos[s.root_body]
        root_quat = s.data.xquat[s.root_body]
        obj = s.object_pose()
        inv = root_quat * np.array([1, -1, -1, -1])
        R = Rotation.from_quat(wxyz_to_xyzw(root_quat)).as_matrix()
        return np.concatenate([R.T @ (obj[:3] - root_pos), quat_multiply(inv, obj[3:])])

    def _seed_test(self, grasps: GraspSet, i: int, measure: bool = True) -> tuple[bool, float, float]:
        s, cfg = self.scene, self.config
        self._set_gravity(False)
        self._approach(grasps, i)
        if measure:
            self._squeezed()
        before = self._object_in_hand()

        def holding() -> tuple[bool, float, float]:
            dt, da = _delta(before, self._object_in_hand())
            return dt < cfg.seed_max_translation_m and da < cfg.seed_max_rotation_deg, dt, da

        def run(steps, motion=None) -> bool:
            # steps in chunks of 25, stopping early once the object has left the hand
            for k in range(steps):
                if motion is not None:
                    motion(k)
                mujoco.mj_step(s.model, s.data)
                if (k + 1) % 25 == 0:
                    self._check_stable()
                    if not holding()[0]:
                        return False
            return True

        self._set_gravity(True)
        try:
            ok = run(cfg.seed_settle_steps)
            base = s.data.mocap_pos[s.mocap_id].copy()
            period = int(round(1.0 / (cfg.seed_shake_hz * cfg.timestep)))
            for axis in range(3):
                if not ok:
                    break

                def shake(k, axis=axis):
                    offset = np.zeros(3)
                    offset[axis] = cfg.seed_shake_amplitude_m * np.sin(2 * np.pi * (k + 1) / period)
                    s.data.mocap_pos[s.mocap_id] = base + offset

                ok = run(period, shake)
            s.data.mocap_pos[s.mocap_id] = base
            if ok:
                run(cfg.seed_settle_steps)
        finally:
            self._set_gravity(False)
        return holding()

    # ------------------------------------------------------------------ static metrics

    def voxels(self, pitch: float) -> np.ndarray:
        if pitch not in self._voxels:
            self._voxels[pitch] = object_voxels(self.obj, pitch)
        return self._voxels[pitch]

    def coal_penetration(self, wrist_pos, wrist_quat, joints) -> float:
        """Largest depth (m, ≥ 0) of a hand collision geom inside a convex piece of the object."""
        poses = self.hand.geom_poses(wrist_pos, wrist_quat, joints)
        lo, hi = self.obj.bounds
        depth = 0.0
        for geom, T in zip(self.hand.geoms, poses):
            reach = float(np.max(np.linalg.norm(geom.key_points, axis=1)) + geom.radius)
            c = T[:3, 3]
            if np.any(c + reach < lo) or np.any(c - reach > hi):
                continue
            for piece in self.obj.pieces:
                if np.any(c + reach < piece.vertices.min(0)) or np.any(c - reach > piece.vertices.max(0)):
                    continue
                d, *_ = signed_distance(geom.shape, T, piece.shape, IDENTITY)
                depth = max(depth, -d)
        return depth

    def self_penetration(self, wrist_pos, wrist_quat, joints) -> float:
        """Deepest overlap (m, ≥ 0) between the hand's own links at a posture, as static_metrics measures it."""
        self.scene.reset(wrist_pos, wrist_quat, joints)
        return max(0.0, -self.scene.hand_hand_min_distance())

    def _contacts_here(self) -> tuple[list, float]:
        """Hand–object contacts within ``contact_distance_m`` of the current state, and the hand's
        self penetration; the state itself is left as it was (only derived quantities change)."""
        s, cfg = self.scene, self.config
        m = s.model
        m.geom_margin[self._object_margin] = cfg.contact_distance_m
        m.geom_gap[self._object_margin] = cfg.contact_distance_m
        try:
            mujoco.mj_forward(m, s.data)
            contacts = s.hand_object_contacts()
            self_pen = max(0.0, -s.hand_hand_min_distance())
        finally:
            m.geom_margin[self._object_margin] = 0.0
            m.geom_gap[self._object_margin] = 0.0
            mujoco.mj_forward(m, s.data)
        return contacts, self_pen

    def _grip(self, contacts) -> tuple[float, int]:
        """(ε, links in contact) of contacts from :meth:`_contacts_here`."""
        s, cfg = self.scene, self.config
        near = [c for c in contacts if c[1] < cfg.contact_distance_m]
        points, normals = link_contacts(near, cfg.contact_distance_m)
        centre = s.data.xipos[s.object_body].copy()
        eps = epsilon_q1(np.array(points), np.array(normals), centre, cfg.q1_friction_scale * cfg.friction[0], cfg.q1_cone_edges) if points else 0.0
        return eps, len({c[0] for c in near})

    def _squeezed(self) -> None:
        """Record ε and the links in contact at the squeezed posture the simulation reached."""
        eps, links = self._grip(self._contacts_here()[0])
        self._at_squeeze = {"epsilon_squeezed": eps, "contact_count_squeezed": float(links)}

    def static_metrics(self, grasps: GraspSet, i: int) -> dict:
        s, cfg = self.scene, self.config
        t, q, th = grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i]
        s.reset(t, q, th)
        contacts, self_pen = self._contacts_here()
        mj_depth = max([0.0] + [-c[1] for c in contacts])
        eps, links = self._grip(contacts)
        poses = self.hand.geom_poses(t, q, th)
        volumes = [penetration_volume(self.hand, poses, self.voxels(p), p) * 1e6 for p in cfg.voxel_pitches_m]
        return {
            "penetration_depth_mm": 1e3 * self.coal_penetration(t, q, th),
            "penetration_depth_mujoco_mm": 1e3 * mj_depth,
            "penetration_volume_cm3": volumes,
            "self_penetration_mm": 1e3 * self_pen,
            "epsilon": eps,
            "contact_count": links,
        }

    # ------------------------------------------------------------------ entry

    def simulate(self, grasps: GraspSet, i: int, measure: bool = True) -> dict:
        """The verdict of grasp ``i`` alone: initial penetration check, then the setting's test
        (with ε and the links in contact at the squeezed posture it reached; NaN if not simulated,
        or with ``measure`` False: the verdict alone, which these figures leave unchanged, in about
        a fifth less time, ε's linear program being the costly part)."""
        unmeasured = {"object_translation_m": np.nan, "object_rotation_deg": np.nan, "epsilon_squeezed": np.nan, "contact_count_squeezed": np.nan}
        self._at_squeeze = {k: unmeasured[k] for k in ("epsilon_squeezed", "contact_count_squeezed")}
        if self._initial_penetration(grasps, i):
            return {"success": False, "failure": "initial_penetration", **unmeasured}
        try:
            ok, dt, da = (self._fc_test if self.config.setting == "fc" else self._seed_test)(grasps, i, measure)
        except _Unstable:
            return {"success": False, "failure": "unstable", **unmeasured}
        finally:
            self.scene.data.xfrc_applied[:] = 0.0
        failure = "" if ok else ("dropped" if self.config.setting == "fc" else "slipped")
        return {"success": ok, "failure": failure, "object_translation_m": dt, "object_rotation_deg": da, **self._at_squeeze}

    def judge_one(self, grasps: GraspSet, i: int) -> dict:
        t0 = time.perf_counter()
        row = self.simulate(grasps, i)
        t1 = time.perf_counter()
        row.update(self.static_metrics(grasps, i))
        row["seconds_simulation"] = t1 - t0
        row["seconds_metrics"] = time.perf_counter() - t1
        return row

    def rows(self, grasps: GraspSet, indices=None, progress: bool = False, metrics: bool = True) -> list[dict]:
        """One row per grasp of ``indices`` (all by default): :meth:`judge_one`, or
        :meth:`simulate`'s verdict alone (``measure`` off) without ``metrics``."""
        indices = range(len(grasps)) if indices is None else indices
        if progress:
            from tqdm import tqdm

            indices = tqdm(indices, desc="judging", unit="grasp")
        if metrics:
            return [self.judge_one(grasps, i) for i in indices]
        return [self.simulate(grasps, i, measure=False) for i in indices]

    def __call__(self, grasps: GraspSet, indices=None, progress: bool = False) -> JudgeResult:
        _check(self.hand, grasps)
        return _result(self.rows(grasps, indices, progress), self.config)


def _check(hand, grasps: GraspSet, workers: int = 1) -> None:
    check_grasps(hand, grasps)
    check_workers(workers)


def _result(rows: list[dict], config: JudgeConfig, meta: dict | None = None) -> JudgeResult:
    k = len(rows)
    fields = {}
    for name in _PER_GRASP:
        values = [r[name] for r in rows]
        if name == "success":
            fields[name] = np.array(values, dtype=bool)
        elif name == "failure":
            fields[name] = np.array(values, dtype=str) if k else np.zeros(0, dtype=str)
        elif name == "contact_count":
            fields[name] = np.array(values, dtype=int)
        else:
            fields[name] = np.array(values, dtype=float)
    fields["penetration_volume_cm3"] = np.array([r["penetration_volume_cm3"] for r in rows], dtype=float).reshape(k, len(config.voxel_pitches_m))
    return JudgeResult(config=config, meta=dict(meta or {}), **fields)


# ---------------------------------------------------------------------- parallel judging

_WORKER: dict = {}


def _worker_run(indices: list[int]) -> list[dict]:
    state = _WORKER
    if "judge" not in state:
        state["judge"] = Judge(state["hand"], state["obj"], state["config"])
    return state["judge"].rows(state["grasps"], indices, metrics=state["metrics"])


def _rows(hand, obj, grasps: GraspSet, config: JudgeConfig, workers: int, progress: bool, metrics: bool) -> list[dict]:
    """One row per grasp (``Judge.judge_one``, or ``Judge.simulate`` without ``metrics``), over
    ``workers`` processes (fork)."""
    k = len(grasps)
    if workers <= 1 or k <= 1:
        return Judge(hand, obj, config).rows(grasps, progress=progress, metrics=metrics)
    chunks = work_chunks(k, workers)
    _WORKER.clear()
    _WORKER.update(hand=hand, obj=obj, config=config, grasps=grasps, metrics=metrics)
    ctx = multiprocessing.get_context("fork")
    rows: list[dict | None] = [None] * k
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=k, desc="judging", unit="grasp")
    try:
        with ctx.Pool(workers, initializer=worker_ignores_interrupt) as pool:
            for chunk, out in zip(chunks, pool.imap(_worker_run, chunks)):
                for i, row in zip(chunk, out):
                    rows[i] = row
                if bar is not None:
                    bar.update(len(chunk))
    finally:
        _WORKER.clear()
        if bar is not None:
            bar.close()
    return rows


def judge(hand, obj, grasps: GraspSet, config: JudgeConfig | None = None, workers: int = 1, progress: bool = False) -> JudgeResult:
    """Judge ``grasps`` of ``hand`` on ``obj`` (an ObjectGeometry; grasps in its frame).

    With ``workers`` > 1 the grasps are spread over processes (fork); every grasp is simulated
    from a fresh reset, so results do not depend on the number of workers.
    """
    config = config or JudgeConfig()
    _check(hand, grasps, workers)
    meta = {"provenance": provenance(), "hand": hand.name, "object": obj.name}
    return _result(_rows(hand, obj, grasps, config, workers, progress, metrics=True), config, meta)


def verdicts(hand, obj, grasps: GraspSet, config: JudgeConfig | None = None, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(success, failure reason) of each grasp: :func:`judge`'s verdicts without its static
    metrics (penetration, ε, volumes), which cost about a sixth of a judged grasp's time, and
    without ε at the squeezed posture (about a fifth of what remains)."""
    config = config or JudgeConfig()
    _check(hand, grasps, workers)
    rows = _rows(hand, obj, grasps, config, workers, False, metrics=False)
    return np.array([r["success"] for r in rows], dtype=bool), np.array([r["failure"] for r in rows], dtype=str).reshape(len(rows))
