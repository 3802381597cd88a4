"""HumanBodyBones maps and retargeting to the normalized humanoid (model/motion/humanoid.py)."""
import json
from pathlib import Path

import numpy as np
import pytest

from bodyformer.model.errors import UserError
from bodyformer.model.motion import rotations as rot
from bodyformer.model.motion.bvh import read_bvh
from bodyformer.model.motion.humanoid import (BANDAI_MAP, HUMAN_BODY_BONES, TRINITY_MAP, VRM_NAMES,
                                              HumanoidRetarget, default_bone_map, load_bone_map, to_unity)
from bodyformer.model.motion.skeleton import (clip_from_bvh, forward_kinematics, skeleton_from_dict,
                                              skeleton_to_dict, with_reference_pose)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
needs_shared = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is absent (fixtures and mocap)")
BANDAI_DIR = DATA / "bandai-namco" / "dataset-1" / "data"
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def _angle_deg(q):
    return np.degrees(2 * np.arccos(np.clip(np.abs(np.asarray(q)[..., 3]), 0, 1)))


@pytest.fixture(scope="module")
def bandai():
    files = [BANDAI_DIR / f"dataset-1_{c}_normal_001.bvh" for c in ("bow", "bye", "guide", "respond")]
    clips = [clip_from_bvh(read_bvh(f)) for f in files]
    skel = with_reference_pose(clips[0].skeleton, clips)
    return skel, clips


@pytest.fixture(scope="module")
def trinity():
    path = sorted((DATA / "fixtures" / "genea2020-trinity").glob("*.bvh"))[0]
    return clip_from_bvh(read_bvh(path))


def test_names_and_vrm_names():
    assert len(HUMAN_BODY_BONES) == len(set(HUMAN_BODY_BONES)) == 55
    assert VRM_NAMES["LeftUpperArm"] == "leftUpperArm" and VRM_NAMES["Hips"] == "hips"
    assert VRM_NAMES["LeftThumbProximal"] == "leftThumbMetacarpal"
    assert VRM_NAMES["RightLittleDistal"] == "rightLittleDistal"
    assert set(BANDAI_MAP.values()) <= set(HUMAN_BODY_BONES)
    assert set(TRINITY_MAP.values()) <= set(HUMAN_BODY_BONES)


def test_user_map_from_json(tmp_path):
    good = tmp_path / "map.json"
    good.write_text(json.dumps({"pelvis": "Hips", "l_arm": "leftUpperArm"}))
    assert load_bone_map(good) == {"pelvis": "Hips", "l_arm": "LeftUpperArm"}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"pelvis": "Pelvis"}))
    with pytest.raises(UserError, match="Pelvis"):
        load_bone_map(bad)
    with pytest.raises(UserError, match="no such"):
        load_bone_map(tmp_path / "missing.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(UserError):
        load_bone_map(tmp_path / "broken.json")


@needs_shared
def test_builtin_maps_fit_their_skeletons(bandai, trinity):
    skel, _ = bandai
    assert default_bone_map(skel) == BANDAI_MAP
    assert set(skel.names) - set(BANDAI_MAP) == {"joint_Root"}
    assert default_bone_map(trinity.skeleton) == TRINITY_MAP
    with pytest.raises(UserError, match="not in the skeleton"):
        HumanoidRetarget(skel, {"Hips": "Hips", "Nope": "Spine"})


@needs_shared
@pytest.mark.parametrize("which", ["bandai", "trinity"])
def test_tpose_streams_identity_and_looks_like_a_tpose(which, bandai, trinity):
    skel = bandai[0] if which == "bandai" else trinity.skeleton
    rt = HumanoidRetarget(skel)
    quats = rt.to_normalized(rt.tpose_local_rot())
    assert set(quats) == set(rt.bones) and len(rt.bones) == len(default_bone_map(skel))
    for b, q in quats.items():
        assert np.allclose(q, IDENTITY, atol=1e-9), b
    # geometry of the constructed T-pose: Y up, facing +Z, character's left at +X
    P = rt.tpose_positions_m()
    j = rt.joint_of
    assert P[j["Head"], 1] > P[j["Chest"], 1] > P[j["Hips"], 1] > P[j["LeftFoot"], 1]
    assert P[j["LeftHand"], 0] > P[j["LeftLowerArm"], 0] > P[j["LeftUpperArm"], 0] > 0.1
    assert P[j["RightHand"], 0] < P[j["RightLowerArm"], 0] < P[j["RightUpperArm"], 0] < -0.1
    assert abs(P[j["LeftHand"], 1] - P[j["LeftUpperArm"], 1]) < 1e-6  # arms horizontal
    assert P[j["LeftToes"], 2] > P[j["LeftFoot"], 2]  # feet point forward
    # VMC rest positions: plausible, never zero
    rest = rt.rest_positions_m()
    assert 0.7 < rest["Hips"][1] < 1.2
    assert all(np.linalg.norm(v) > 1e-3 for v in rest.values())
    assert rest["LeftUpperArm"][0] > 0 and rest["RightUpperArm"][0] < 0


@needs_shared
@pytest.mark.parametrize("which", ["bandai", "trinity"])
def test_raising_the_left_arm_rotates_left_upper_arm_about_forward(which, bandai, trinity):
    skel = bandai[0] if which == "bandai" else trinity.skeleton
    rt = HumanoidRetarget(skel)
    local = rt.tpose_local_rot()
    arm = rt.joint_of["LeftUpperArm"]
    parent = skel.parents[arm]
    W = rt.tpose_world
    theta = np.deg2rad(60.0)
    raise_world = rot.axis_rotation("Z", theta)  # +X swung towards +Y: the arm goes up
    local[arm] = W[parent].T @ raise_world @ W[arm]
    P0 = forward_kinematics(skel, rt.tpose_local_rot())
    P1 = forward_kinematics(skel, local)
    hand = rt.joint_of["LeftHand"]
    assert P1[hand, 1] > P0[hand, 1] + 0.2  # the hand really went up
    quats = rt.to_normalized(local)
    expect = np.array([0.0, 0.0, np.sin(theta / 2), np.cos(theta / 2)])
    assert np.allclose(quats["LeftUpperArm"], expect, atol=1e-9)
    for b, q in quats.items():
        if b != "LeftUpperArm":
            assert np.allclose(q, IDENTITY, atol=1e-9), b
    # in Unity's axes (VMC) the same rotation is about -Z
    _, q_unity = to_unity(None, quats["LeftUpperArm"])
    assert np.allclose(q_unity, [0, 0, -np.sin(theta / 2), np.cos(theta / 2)])


@needs_shared
def test_bandai_data_streams_natural_rotations(bandai):
    """On real mocap the elbow hinges about the vertical axis (T-pose arm along X, palm down),
    the knee about the lateral axis, and the spine carries no big twist."""
    skel, clips = bandai
    rt = HumanoidRetarget(skel)
    local = np.concatenate([c.local_rot for c in clips])
    q = rt.to_normalized(local)

    def axes(bone, min_deg=20.0):
        qq = q[bone] * np.sign(q[bone][:, 3:4] + 1e-12)
        big = _angle_deg(qq) > min_deg
        ax = qq[big, :3] / np.linalg.norm(qq[big, :3], axis=1, keepdims=True)
        return np.abs(ax).mean(axis=0), big.sum()

    for elbow in ("LeftLowerArm", "RightLowerArm"):
        mean_axis, n = axes(elbow)
        assert n > 100 and mean_axis[1] > 0.7, (elbow, mean_axis)
    knee_axis, n = axes("LeftLowerLeg", 10.0)
    assert n > 10 and knee_axis[0] > 0.9
    for bone in ("Spine", "Chest", "LeftShoulder"):
        assert np.median(_angle_deg(q[bone])) < 30, bone
    # arms hang down in these clips: the upper arm is lowered from the T-pose about +/-Z
    arm_axis, _ = axes("LeftUpperArm", 40.0)
    assert arm_axis[2] > 0.6
    # the reference pose travels with the skeleton
    again = HumanoidRetarget(skeleton_from_dict(skeleton_to_dict(skel)))
    assert np.allclose(again.tpose_world, rt.tpose_world)


def test_to_unity_flips_handedness():
    p, q = to_unity([1.0, 2.0, 3.0], [0.1, 0.2, 0.3, 0.9])
    assert np.allclose(p, [-1, 2, 3]) and np.allclose(q, [0.1, -0.2, -0.3, 0.9])
    # a rotation mirrored through the YZ plane: R' = M R M with M = diag(-1, 1, 1)
    R = rot.euler_to_matrix([20.0, 30.0, 40.0], "ZXY")
    M = np.diag([-1.0, 1.0, 1.0])
    _, qu = to_unity(None, rot.matrix_to_quat(R))
    assert np.allclose(rot.quat_to_matrix(qu), M @ R @ M)


@needs_shared
def test_trinity_rest_pose_is_already_almost_the_tpose(trinity):
    rt = HumanoidRetarget(trinity.skeleton)
    q = rt.to_normalized(np.broadcast_to(np.eye(3), (trinity.skeleton.num_joints, 3, 3)))
    for b in ("Hips", "Spine", "Chest", "Head", "LeftUpperArm", "LeftLowerArm", "RightUpperArm",
              "LeftUpperLeg", "LeftLowerLeg", "LeftFoot"):
        assert _angle_deg(q[b]) < 10.0, b


@needs_shared
@pytest.mark.parametrize("which", ["bandai", "trinity"])
def test_batched_bones_follow_the_per_bone_definition(which, bandai, trinity):
    """All bones in one array (the live path, one pose at a time) give what the module docstring
    defines bone by bone, N_b = W_b @ Wt_b^T and N_parent^T @ N_b, on real mocap frames."""
    from bodyformer.model.motion.skeleton import world_transforms

    clip = bandai[1][2] if which == "bandai" else trinity
    skel = bandai[0] if which == "bandai" else trinity.skeleton
    rt = HumanoidRetarget(skel)
    local = clip.local_rot[np.linspace(0, len(clip.local_rot) - 1, 12).astype(int)]
    W, _ = world_transforms(skel, local, np.zeros(local.shape[:-1]))
    N = {b: W[:, j] @ rt.tpose_world[j].T for b, j in rt.joint_of.items()}
    stack = rt.normalized_matrix_stack(local)
    q = rt.to_normalized(local)
    assert stack.shape == (len(local), len(rt.bones), 3, 3)
    for i, b in enumerate(rt.bones):
        parent = rt.parent_bone[b]
        expect = N[b] if parent is None else np.swapaxes(N[parent], -1, -2) @ N[b]
        assert np.allclose(stack[:, i], expect, atol=1e-12), b
        assert np.allclose(q[b], rot.matrix_to_quat(expect), atol=1e-12), b
    one = rt.normalized_matrix_stack(local[5])                 # one pose, (J, 3, 3)
    assert np.array_equal(one, stack[5])
    assert not np.allclose(stack[0], stack[-1])                # the frames do differ


def test_a_bridged_upper_chest_keeps_every_bone_where_it_was():
    """The bundled (Bandai) skeleton has no UpperChest; VRoid avatars do, and a receiver that applies
    bone positions would put Neck and the shoulders one UpperChest-length too high. With the bridge
    (identity rotation, half the Chest-to-Neck offset, taken off Chest's children), forward
    kinematics of what is sent puts every bone where the unbridged chain puts it."""
    from bodyformer.model.checkpoint import default_checkpoint_path, load_checkpoint
    from bodyformer.model.motion.humanoid import bridge_upper_chest
    from bodyformer.model.motion.rotations import quat_to_matrix
    from bodyformer.realtime.engine import PoseOutputs

    outputs = PoseOutputs(load_checkpoint(default_checkpoint_path()))
    retarget = outputs.retarget
    assert "UpperChest" not in retarget.bones
    assert outputs.bones[outputs.bones.index("Chest") + 1] == "UpperChest"
    rest = retarget.rest_positions_m()
    plain_bones = list(retarget.bones)
    plain_offsets = np.array([rest[b] for b in plain_bones])
    rng = np.random.default_rng(0)
    vector = np.asarray(load_checkpoint(default_checkpoint_path()).stats["pose_mean"], np.float64)
    vector = vector + 0.3 * rng.standard_normal(vector.shape)      # a pose far from the mean
    _, _, quats = outputs.decode(vector)
    bridged_R = quat_to_matrix(quats[outputs.n_joints:])
    assert np.allclose(bridged_R[outputs.bones.index("UpperChest")], np.eye(3))
    plain_R = np.delete(bridged_R, outputs.bones.index("UpperChest"), axis=0)
    parent = dict(retarget.parent_bone, UpperChest="Chest")
    for b in plain_bones:
        if parent.get(b) == "Chest":
            parent[b] = "UpperChest"

    def world(bones, offsets, R, parents):
        Rw, Pw = {}, {}
        for b, off, r in zip(bones, offsets, R):
            p = parents[b]
            Rw[b] = r if p is None else Rw[p] @ r
            Pw[b] = off if p is None else Pw[p] + Rw[p] @ off
        return Pw

    before = world(plain_bones, plain_offsets, plain_R, retarget.parent_bone)
    after = world(outputs.bones, outputs.rest_offsets_m, bridged_R, parent)
    for b in plain_bones:
        np.testing.assert_allclose(after[b], before[b], atol=1e-9, err_msg=b)
    assert abs(after["Neck"][1] - after["UpperChest"][1]) > 0.03      # not a zero-length bone

    same = bridge_upper_chest(outputs.bones, parent, outputs.rest_offsets_m)   # has one: unchanged
    assert same[0] == outputs.bones and same[2] is None
