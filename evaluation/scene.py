"""The MuJoCo scene of a grasp, DexGraspBench's way.

The hand (its Menagerie MJCF under a free root) is welded to a mocap body and moved through it;
the object is a free body made of its convex pieces (MuJoCo collides a mesh by its hull, so a
non-convex object enters as pieces), with uniform density giving it the configured mass. Every
geom gets the protocol's friction and condim; hand geoms the protocol's solref/solimp; hand
actuators the protocol's position gain. The world frame is the object's frame at rest, so grasp
poses (given in the object frame) are used as they are.
"""

from __future__ import annotations

import mujoco
import numpy as np

from optigrasp.kinematics.tree import is_below
from optigrasp.mjcf import ROOT_BODY, ROOT_JOINT

__all__ = ["GraspScene", "MOCAP_BODY", "OBJECT_BODY", "OBJECT_JOINT"]

MOCAP_BODY = "hand_mocap"
OBJECT_BODY = "object"
OBJECT_JOINT = "object_free"


SCENE_MEMORY_BYTES = 64 * 2**20


class GraspScene:
    """A compiled hand–object scene plus the index bookkeeping the judge needs.

    Args:
        hand: a HandModel.
        obj: an ObjectGeometry (its convex pieces are the object's collision geometry).
        config: a JudgeConfig (physics constants).
        gravity: whether gravity acts (off in the "fc" setting).
        object_margin: collision margin on object geoms, m (contacts are reported within it).
    """

    def __init__(self, hand, obj, config, gravity: bool = False, object_margin: float = 0.0):
        self.hand, self.obj, self.config = hand, obj, config
        spec = hand.spec()
        hand_geoms = list(spec.geoms)
        for g in hand_geoms:
            g.solref[:2] = config.hand_solref
            g.solimp[:3] = config.hand_solimp
        for a in spec.actuators:
            a.gainprm[0] = config.actuator_kp
            a.biasprm[1] = -config.actuator_kp
        # MuJoCo sizes its arena for the model, not for a hand pushed deep into the object: a
        # LEAP sample 2 cm inside a blob made 353 contacts and overflowed the default (15 MB,
        # mujoco.FatalError in mj_forward). 64 MiB holds several times that.
        spec.memory = SCENE_MEMORY_BYTES
        opt = spec.option
        opt.timestep = config.timestep
        opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        opt.impratio = config.impratio
        opt.noslip_iterations = config.noslip_iterations
        # DexGraspBench runs MuJoCo 3.3.2, where multi-point convex collision (multiccd) and
        # constraint islands were off by default; MuJoCo 4 turns both on. Off here, the judge
        # agrees with DexGraspBench on 92.5 % of the 240 calibration grasps instead of 88.8 %
        # (benchmarks/bench_judge.py; with MuJoCo 3.3.2 itself: 92.9 %).
        opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD | mujoco.mjtDisableBit.mjDSBL_ISLAND
        if gravity:
            opt.gravity = [0.0, 0.0, -config.gravity]
        else:
            opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
        spec.worldbody.add_body(name=MOCAP_BODY, mocap=True)
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_WELD,
            name1=MOCAP_BODY,
            name2=ROOT_BODY,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            solimp=[0.9, 0.95, 0.001, 0.5, 2],
            data=[0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0],  # anchor, relpose (identity), torquescale 1
        )
        body = spec.worldbody.add_body(name=OBJECT_BODY)
        body.add_freejoint(name=OBJECT_JOINT)
        density = config.object_mass_kg / obj.pieces_volume
        for i, piece in enumerate(obj.pieces):
            spec.add_mesh(name=f"object_piece_{i}", uservert=piece.vertices.ravel())
            body.add_geom(
                name=f"object_collision_{i}",
                type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=f"object_piece_{i}",
                density=density,
                margin=object_margin,
                gap=object_margin,
            )
        for g in spec.geoms:
            g.friction[:2] = config.friction
            g.condim = config.condim
        self.spec = spec
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.object_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
        self.root_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ROOT_BODY)
        self.mocap_id = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, MOCAP_BODY)])
        self.root_qpos = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, ROOT_JOINT)])
        self.object_qpos = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)])
        self.joint_qpos = np.array(
            [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in hand.joint_names]
        )
        hand_bodies = {b for b in range(m.nbody) if is_below(m, b, self.root_body) or b == self.root_body}
        self.geom_is_hand = np.array([int(m.geom_bodyid[g]) in hand_bodies for g in range(m.ngeom)])
        self.geom_is_object = m.geom_bodyid == self.object_body

    # ------------------------------------------------------------------ state

    def reset(self, wrist_pos, wrist_quat, joints) -> None:
        """Hand at a pose (mocap with it, controls holding the joints), object at rest at identity."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.root_qpos : self.root_qpos + 3] = wrist_pos
        d.qpos[self.root_qpos + 3 : self.root_qpos + 7] = wrist_quat
        d.qpos[self.joint_qpos] = joints
        d.qpos[self.object_qpos : self.object_qpos + 7] = [0, 0, 0, 1, 0, 0, 0]
        d.mocap_pos[self.mocap_id] = wrist_pos
        d.mocap_quat[self.mocap_id] = wrist_quat
        d.ctrl[:] = self.hand.joints_to_ctrl(joints)
        mujoco.mj_forward(m, d)

    def object_pose(self) -> np.ndarray:
        """(7,) object position and wxyz quaternion."""
        return self.data.qpos[self.object_qpos : self.object_qpos + 7].copy()

    def hand_object_contacts(self):
        """Contacts between hand and object: list of (hand body name, dist, pos, normal into the object)."""
        m, d = self.model, self.data
        out = []
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if self.geom_is_hand[g1] and self.geom_is_object[g2]:
                hand_geom, normal = g1, np.array(c.frame[:3])
            elif self.geom_is_hand[g2] and self.geom_is_object[g1]:
                hand_geom, normal = g2, -np.array(c.frame[:3])
            else:
                continue
            out.append((m.body(int(m.geom_bodyid[hand_geom])).name, float(c.dist), np.array(c.pos), normal))
        return out

    def hand_hand_min_distance(self) -> float:
        """Smallest contact distance between two hand geoms (0 when none touch)."""
        d = self.data
        dists = [float(c.dist) for c in d.contact[: d.ncon] if self.geom_is_hand[int(c.geom1)] and self.geom_is_hand[int(c.geom2)]]
        return min(dists, default=0.0)
