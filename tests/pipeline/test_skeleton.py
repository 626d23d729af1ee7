import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core import skeleton as sk


def random_state(rng, T=5):
    root = rng.normal(size=(T, 3))
    R = Rotation.random(T * sk.N_LINKS, random_state=rng).as_matrix().reshape(T, sk.N_LINKS, 3, 3)
    lengths = rng.uniform(0.3, 0.6, size=sk.N_LINKS)
    return root, R, lengths


def test_tree_definition():
    assert sk.CHAINS[3] == (0, 1, 2) and sk.CHAINS[6] == (3, 4, 5) and sk.CHAINS[0] == ()
    assert [sk.LINKS[i][1] for i in range(sk.N_LINKS)] == list(range(1, 7))
    assert sk.BODY25 == (1, 9, 10, 11, 12, 13, 14) and sk.COCO18 == (1, 8, 9, 10, 11, 12, 13)
    assert [sk.MIRROR[sk.MIRROR[j]] for j in range(7)] == list(range(7))
    assert len(sk.skeleton_hash()) == 16


def test_forward_kinematics_follows_the_chain():
    rng = np.random.default_rng(0)
    root, R, lengths = random_state(rng)
    joints = sk.forward_kinematics(root, R, lengths)
    for parent, child in sk.LINKS:
        link = child - 1
        expected = joints[:, parent] + lengths[link] * R[:, link, :, 2]
        np.testing.assert_allclose(joints[:, child], expected, atol=1e-12)
    np.testing.assert_allclose(joints[:, 0], root)


def test_ik_round_trip_recovers_state_up_to_twist():
    rng = np.random.default_rng(1)
    root, R, lengths = random_state(rng, T=20)
    joints = sk.forward_kinematics(root, R, lengths)
    root2, R2, lengths2 = sk.inverse_kinematics(joints)
    np.testing.assert_allclose(root2, root, atol=1e-12)
    np.testing.assert_allclose(lengths2, lengths, atol=1e-12)
    np.testing.assert_allclose(R2[..., :, 2], R[..., :, 2], atol=1e-12)  # link axes agree
    np.testing.assert_allclose(np.einsum("...ij,...kj->...ik", R2, R2), np.broadcast_to(np.eye(3), R2.shape),
                               atol=1e-12)
    assert np.all(np.linalg.det(R2) > 0.999)
    np.testing.assert_allclose(sk.forward_kinematics(root2, R2, lengths2), joints, atol=1e-12)


def test_ik_twist_uses_the_pelvis_lateral_axis():
    joints = np.array([[[0, 0, 1.4], [0, -0.1, 0.9], [0.1, -0.1, 0.5], [0, -0.1, 0.1],
                        [0, 0.1, 0.9], [0, 0.1, 0.5], [0, 0.1, 0.1]]], float)
    _, R, _ = sk.inverse_kinematics(joints)
    for link in range(sk.N_LINKS):
        assert R[0, link, :, 0] @ np.array([0, 1.0, 0]) > 0.9  # x axis towards the left hip


def test_ik_rejects_coincident_joints():
    joints = np.zeros((1, 7, 3))
    with pytest.raises(ValueError, match="zero length"):
        sk.inverse_kinematics(joints)


def test_jacobians_match_numerical_derivatives():
    rng = np.random.default_rng(2)
    root, R, lengths = random_state(rng, T=3)
    d_rot, d_len = sk.fk_jacobians(R, lengths)
    eps = 1e-6
    for link in range(sk.N_LINKS):
        for axis in range(3):
            w = np.zeros(3)
            w[axis] = eps
            Rp, Rm = R.copy(), R.copy()
            Rp[:, link] = R[:, link] @ Rotation.from_rotvec(w).as_matrix()
            Rm[:, link] = R[:, link] @ Rotation.from_rotvec(-w).as_matrix()
            numeric = (sk.forward_kinematics(root, Rp, lengths) - sk.forward_kinematics(root, Rm, lengths)) / (2 * eps)
            np.testing.assert_allclose(d_rot[:, :, :, link, axis], numeric, atol=1e-8)
        dl = np.zeros(sk.N_LINKS)
        dl[link] = eps
        numeric = (sk.forward_kinematics(root, R, lengths + dl) - sk.forward_kinematics(root, R, lengths - dl)) / (2 * eps)
        np.testing.assert_allclose(d_len[:, :, :, link], numeric, atol=1e-8)


def test_jacobian_w_r_t_rotation_has_the_paper_form():
    rng = np.random.default_rng(3)
    _, R, lengths = random_state(rng, T=1)
    d_rot, _ = sk.fk_jacobians(R, lengths)
    # right foot (3) w.r.t. the right thigh (link 1): l [-R e2, R e1, 0]
    expected = lengths[1] * np.stack([-R[0, 1, :, 1], R[0, 1, :, 0], np.zeros(3)], axis=-1)
    np.testing.assert_allclose(d_rot[0, 3, :, 1, :], expected)
    assert np.all(d_rot[0, 3, :, 3:, :] == 0)  # left-leg links do not move the right foot


def test_frames_from_axes_handles_parallel_hint():
    R = sk.frames_from_axes(np.array([[0, 0, 1.0], [1.0, 0, 0]]), np.array([0, 0, 1.0]))
    np.testing.assert_allclose(R[:, :, 2], [[0, 0, 1], [1, 0, 0]], atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_link_lengths_from_stature():
    lengths = sk.link_lengths_from_stature(1.7)
    assert lengths[1] == pytest.approx(0.245 * 1.7) and lengths[2] == pytest.approx(0.246 * 1.7)
    assert lengths[0] == lengths[3] and lengths[1] == lengths[4]
