"""Three kinematics backends (Pinocchio, CasADi, torch) against MuJoCo's mj_kinematics."""

from __future__ import annotations

import casadi as ca
import mujoco
import numpy as np
import pytest
import torch

from optigrasp.kinematics.casadi_fk import body_transforms, quat_matrix
from optigrasp.mjcf import ROOT_JOINT
from tests.conftest import random_grasps

N_SAMPLES = 100


def mujoco_bodies(hand, t, q, th):
    """World rotations (nb, 3, 3) and positions (nb, 3) of the tree's bodies from MuJoCo."""
    m = hand.mjmodel
    d = mujoco.MjData(m)
    adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, ROOT_JOINT)]
    d.qpos[adr : adr + 3], d.qpos[adr + 3 : adr + 7] = t, q
    for name, value in zip(hand.joint_names, th):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = value
    mujoco.mj_kinematics(m, d)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in hand.body_names]
    return d.xmat[ids].reshape(-1, 3, 3).copy(), d.xpos[ids].copy()


def local_to_world(R, p, hand):
    c = hand.contact_candidates
    return np.einsum("nij,nj->ni", R[c.body], c.pos) + p[c.body]


def test_every_body_is_in_the_tree(hand):
    m = hand.mjmodel
    hand_bodies = {m.body(b).name for b in range(2, m.nbody)}
    assert set(hand.body_names) == hand_bodies
    assert hand.joint_names == tuple(m.joint(j).name for j in range(1, m.njnt))


def test_numpy_matches_mujoco(hand, rng):
    for t, q, th in zip(*random_grasps(hand, rng, N_SAMPLES)):
        R_mj, p_mj = mujoco_bodies(hand, t, q, th)
        T = hand.body_poses(t, q, th)
        np.testing.assert_allclose(T[:, :3, 3], p_mj, atol=1e-9, rtol=0)
        np.testing.assert_allclose(T[:, :3, :3], R_mj, atol=1e-9, rtol=0)
        np.testing.assert_allclose(hand.contact_points(t, q, th), local_to_world(R_mj, p_mj, hand), atol=1e-9, rtol=0)
        fk = hand.forward_kinematics(t, q, th)
        assert list(fk) == list(hand.body_names)


def test_casadi_matches_mujoco(hand, rng):
    tt, qq = ca.SX.sym("t", 3), ca.SX.sym("q", 4)
    jj = ca.SX.sym("j", hand.n_joints)
    T = body_transforms(hand.tree, quat_matrix(qq), tt, jj)
    f = ca.Function("fk", [tt, qq, jj], [ca.vertcat(*[ca.reshape(R, 9, 1) for R, _ in T]), ca.vertcat(*[p for _, p in T])])
    points = hand.casadi_contact_points()
    for t, q, th in zip(*random_grasps(hand, rng, N_SAMPLES)):
        R_mj, p_mj = mujoco_bodies(hand, t, q, th)
        R_flat, p = (np.array(x) for x in f(t, q, th))
        R = R_flat.reshape(-1, 3, 3).transpose(0, 2, 1)  # CasADi reshapes column-major
        np.testing.assert_allclose(p.reshape(-1, 3), p_mj, atol=1e-9, rtol=0)
        np.testing.assert_allclose(R, R_mj, atol=1e-9, rtol=0)
        np.testing.assert_allclose(np.array(points(t, q, th)), local_to_world(R_mj, p_mj, hand), atol=1e-9, rtol=0)


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
def test_torch_matches_mujoco(hand, rng, dtype, atol):
    kin = hand.torch_kinematics()
    t, q, th = random_grasps(hand, rng, N_SAMPLES)
    R, p = kin(*(torch.as_tensor(x, dtype=dtype) for x in (t, q, th)))
    c = hand.contact_candidates
    pts = kin.points(*(torch.as_tensor(x, dtype=dtype) for x in (t, q, th)), torch.as_tensor(c.body), torch.as_tensor(c.pos))
    assert pts.dtype == dtype
    for i in range(N_SAMPLES):
        R_mj, p_mj = mujoco_bodies(hand, t[i], q[i], th[i])
        np.testing.assert_allclose(p[i].double().numpy(), p_mj, atol=atol, rtol=0)
        np.testing.assert_allclose(R[i].double().numpy(), R_mj, atol=atol, rtol=0)
        np.testing.assert_allclose(pts[i].double().numpy(), local_to_world(R_mj, p_mj, hand), atol=atol, rtol=0)


def central_difference(f, x, h=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((f(x + e) - f(x - e)).ravel() / (2 * h))
    return np.stack(cols, axis=1)


def test_casadi_contact_jacobian_matches_finite_differences(hand, rng):
    points = hand.casadi_contact_points()
    x = ca.SX.sym("x", 7 + hand.n_joints)
    out = points(x[:3], x[3:7], x[7:])
    jac = ca.Function("contact_jacobian", [x], [ca.jacobian(ca.reshape(out.T, -1, 1), x)])
    for t, q, th in zip(*random_grasps(hand, rng, 5)):
        x0 = np.concatenate([t, q, th])
        J = np.array(jac(x0))
        J_fd = central_difference(lambda v: np.array(points(v[:3], v[3:7], v[7:])), x0)
        np.testing.assert_allclose(J, J_fd, atol=1e-6, rtol=0)


def test_torch_autograd_matches_finite_differences(hand, rng):
    kin = hand.torch_kinematics()
    c = hand.contact_candidates
    bodies, local = torch.as_tensor(c.body), torch.as_tensor(c.pos)

    def f(v):
        v = torch.as_tensor(v, dtype=torch.float64)[None]
        return kin.points(v[:, :3], v[:, 3:7], v[:, 7:], bodies, local)[0]

    for t, q, th in zip(*random_grasps(hand, rng, 3)):
        x0 = np.concatenate([t, q, th])
        J = torch.autograd.functional.jacobian(f, torch.as_tensor(x0)).reshape(-1, x0.size).numpy()
        J_fd = central_difference(lambda v: f(v).numpy(), x0)
        np.testing.assert_allclose(J, J_fd, atol=1e-6, rtol=0)
