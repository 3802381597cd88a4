"""Humanoid bones: name maps and retargeting to the normalized humanoid (VRM / VMC).

Names.
- ``HUMAN_BODY_BONES``: Unity's HumanBodyBones, PascalCase (Hips, LeftUpperArm, ...), the
  names VMC sends. ``VRM_NAMES`` maps each to its VRM 1.0 humanoid name (camelCase; VRM 1.0
  renamed the thumb: Unity LeftThumbProximal/Intermediate/Distal are VRM leftThumbMetacarpal/
  Proximal/Distal).
- A bone map is ``{skeleton joint name: HumanBodyBones name}``. Built in: Bandai Namco and
  GENEA-2020 Trinity; users give theirs as a JSON object of the same shape (`load_bone_map`).

The normalized humanoid (what VMC receivers and three-vrm expect): right-handed, Y up, the
character faces +Z (so its left is +X), metres, a T-pose in which every bone frame is
world-aligned; a bone's rotation is local to its humanoid parent bone and relative to that
T-pose. (`to_unity` turns it into Unity's left-handed axes for VMC.)

Retargeting (`HumanoidRetarget`), computed once per skeleton:
1. T-pose world frames ``Wt[j]`` for every joint, built root first:
   - Hips: a frame from its rest offsets alone: the direction to the spine is +Y and the left
     hip minus the right hip is +X (this is where the facing comes from); the same for the joint
     the shoulders (or upper arms) hang from, with the neck up and left shoulder minus right
     shoulder +X.
   - every other joint starts from its parent's T-pose frame times its *reference* local
     rotation (``reference_rot``, else ``skeleton.reference_rot``, else the rest pose): a natural
     pose such as the mean pose of the data (`skeleton.with_reference_pose`) carries the actor's
     own twist of each bone. Then it is swung by the smallest rotation that points its bone the T-pose way: spine,
     neck and head up, left arm chain +X, right arm chain -X, legs down. Feet, toes, fingers and
     unmapped leaves keep their reference rotation.
2. Streaming: with world rotations ``W`` of a frame (skeleton world = normalized world: Y up;
   Bandai and Trinity actors face +Z), the normalized world rotation of bone b is
   ``N_b = W_b @ Wt_b^T`` and its local rotation is ``N_parent^T @ N_b`` (Hips: ``N_hips``).
   The T-pose itself streams as identity on every bone.
The Bandai Namco rest pose is not a T-pose (every bone lies along its local X), so its rest
frames say nothing about twist: without a reference pose the spine streams twisted by 90 degrees
and the elbows bend about the wrong axis. Give Bandai skeletons a reference pose
(`with_reference_pose(skeleton, clips)`; it is saved with the skeleton). Skeletons whose rest is
a T-pose (Trinity, CMU, Mixamo) need none.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bodyformer.model.errors import UserError
from bodyformer.model.motion import rotations as rot
from bodyformer.model.motion.skeleton import Skeleton, world_transforms

_BODY = ["Hips", "Spine", "Chest", "UpperChest", "Neck", "Head", "LeftEye", "RightEye", "Jaw"]
_SIDE = ["Shoulder", "UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg", "Foot", "Toes"]
_FINGERS = [f"{f}{p}" for f in ("Thumb", "Index", "Middle", "Ring", "Little")
            for p in ("Proximal", "Intermediate", "Distal")]
HUMAN_BODY_BONES: list[str] = (_BODY + [f"{s}{b}" for s in ("Left", "Right") for b in _SIDE]
                               + [f"{s}{f}" for s in ("Left", "Right") for f in _FINGERS])


def _vrm_name(bone: str) -> str:
    thumb = {"ThumbProximal": "ThumbMetacarpal", "ThumbIntermediate": "ThumbProximal"}
    for unity, vrm in thumb.items():
        if bone.endswith(unity):
            bone = bone[: -len(unity)] + vrm
            break
    return bone[0].lower() + bone[1:]


VRM_NAMES: dict[str, str] = {b: _vrm_name(b) for b in HUMAN_BODY_BONES}
_FROM_VRM = {v: k for k, v in VRM_NAMES.items()}

BANDAI_MAP: dict[str, str] = {
    "Hips": "Hips", "Spine": "Spine", "Chest": "Chest", "Neck": "Neck", "Head": "Head",
    **{f"{j}_{s[0]}": f"{s}{b}" for s in ("Left", "Right")
       for j, b in (("Shoulder", "Shoulder"), ("UpperArm", "UpperArm"), ("LowerArm", "LowerArm"),
                    ("Hand", "Hand"), ("UpperLeg", "UpperLeg"), ("LowerLeg", "LowerLeg"),
                    ("Foot", "Foot"), ("Toes", "Toes"))},
}

_TRINITY_FINGERS = {"Thumb": "Thumb", "Index": "Index", "Middle": "Middle", "Ring": "Ring",
                    "Pinky": "Little"}
TRINITY_MAP: dict[str, str] = {
    "Hips": "Hips", "Spine": "Spine", "Spine1": "Chest", "Spine3": "UpperChest", "Neck": "Neck",
    "Head": "Head",
    **{f"{s}{j}": f"{s}{b}" for s in ("Left", "Right")
       for j, b in (("Shoulder", "Shoulder"), ("Arm", "UpperArm"), ("ForeArm", "LowerArm"),
                    ("Hand", "Hand"), ("UpLeg", "UpperLeg"), ("Leg", "LowerLeg"), ("Foot", "Foot"),
                    ("ToeBase", "Toes"))},
    **{f"{s}Hand{tf}{k}": f"{s}{uf}{p}" for s in ("Left", "Right")
       for tf, uf in _TRINITY_FINGERS.items()
       for k, p in ((1, "Proximal"), (2, "Intermediate"), (3, "Distal"))},
}

BUILTIN_MAPS = {"bandai-namco": BANDAI_MAP, "genea2020-trinity": TRINITY_MAP}

# The next bone along a chain: which child a joint's bone points to.
_SUCCESSOR = {"Hips": ["Spine"], "Spine": ["Chest", "UpperChest", "Neck"],
              "Chest": ["UpperChest", "Neck"], "UpperChest": ["Neck"], "Neck": ["Head"]}
for _s in ("Left", "Right"):
    _SUCCESSOR.update({f"{_s}Shoulder": [f"{_s}UpperArm"], f"{_s}UpperArm": [f"{_s}LowerArm"],
                       f"{_s}LowerArm": [f"{_s}Hand"], f"{_s}Hand": [f"{_s}MiddleProximal"],
                       f"{_s}UpperLeg": [f"{_s}LowerLeg"], f"{_s}LowerLeg": [f"{_s}Foot"],
                       f"{_s}Foot": [f"{_s}Toes"]})

_UP, _LEFT, _DOWN = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])


def _target_direction(bone: str) -> np.ndarray | None:
    """Where the bone points in the T-pose (normalized frame), None: keep the reference."""
    if bone in ("Hips", "Spine", "Chest", "UpperChest", "Neck", "Head"):
        return _UP
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        if bone in (f"{side}Shoulder", f"{side}UpperArm", f"{side}LowerArm", f"{side}Hand"):
            return sign * _LEFT
        if bone in (f"{side}UpperLeg", f"{side}LowerLeg"):
            return _DOWN
    return None


def canonical_bone(name: str) -> str | None:
    """A HumanBodyBones name from its PascalCase or VRM camelCase spelling (None if neither)."""
    if name in VRM_NAMES:
        return name
    return _FROM_VRM.get(name)


def load_bone_map(path) -> dict[str, str]:
    """A user's map from a JSON file ``{"joint name": "HumanBodyBones name"}`` (VRM names work too)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{path}: no such bone map file; check the path") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not a readable JSON bone map ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                             for k, v in data.items()):
        raise UserError(f"{path}: a bone map must be a JSON object of joint name -> bone name")
    return validate_bone_map(data, source=str(path))


def validate_bone_map(bone_map: dict[str, str], skeleton: Skeleton | None = None,
                      source: str = "bone map") -> dict[str, str]:
    """Canonical PascalCase values; unknown bones, repeated bones or missing joints are errors."""
    out: dict[str, str] = {}
    for joint, bone in bone_map.items():
        canon = canonical_bone(bone)
        if canon is None:
            raise UserError(f"{source}: '{bone}' (for joint '{joint}') is not a Unity HumanBodyBones "
                            f"or VRM humanoid bone name")
        if canon in out.values():
            raise UserError(f"{source}: bone '{canon}' is mapped from two joints")
        out[joint] = canon
    if skeleton is not None:
        missing = [j for j in out if j not in skeleton.names]
        if missing:
            raise UserError(f"{source}: joint '{missing[0]}' is not in the skeleton")
        if "Hips" not in out.values():
            raise UserError(f"{source}: no joint is mapped to Hips; every humanoid needs one")
    return out


def default_bone_map(skeleton: Skeleton) -> dict[str, str]:
    """The built-in map whose joints the skeleton has, else joints already named as bones."""
    names = set(skeleton.names)
    for m in (BANDAI_MAP, TRINITY_MAP):
        if set(m) <= names:
            return dict(m)
    own = {n: canonical_bone(n) for n in skeleton.names if canonical_bone(n)}
    if "Hips" in own.values():
        return own
    raise UserError("no humanoid bone map is known for this skeleton; give one as a JSON file "
                    "of joint name -> Unity HumanBodyBones name")


def to_unity(pos=None, quat=None):
    """Right-handed Y-up (+Z facing) -> Unity's left-handed axes, as VMC wants.

    position (x, y, z) -> (-x, y, z); quaternion (x, y, z, w) -> (x, -y, -z, w). Either argument
    may be None; returns (pos, quat) with the same shapes.
    """
    p = q = None
    if pos is not None:
        p = np.array(pos, dtype=np.float64)
        p[..., 0] *= -1.0
    if quat is not None:
        q = np.array(quat, dtype=np.float64)
        q[..., 1:3] *= -1.0
    return p, q


class HumanoidRetarget:
    """Skeleton-local rotations -> normalized-humanoid bone rotations (see module docstring)."""

    def __init__(self, skeleton: Skeleton, bone_map: dict[str, str] | None = None,
                 reference_rot: np.ndarray | None = None):
        self.skeleton = skeleton
        bone_map = validate_bone_map(bone_map if bone_map is not None else default_bone_map(skeleton),
                                     skeleton)
        self.bone_map = bone_map
        J = skeleton.num_joints
        self.bone_of: list[str | None] = [bone_map.get(n) for n in skeleton.names]
        self.joint_of = {b: j for j, b in enumerate(self.bone_of) if b is not None}
        self.bones: list[str] = [b for b in self.bone_of if b is not None]
        self.parent_bone: dict[str, str | None] = {}
        for j, b in enumerate(self.bone_of):
            if b is None:
                continue
            p = skeleton.parents[j]
            while p >= 0 and self.bone_of[p] is None:
                p = skeleton.parents[p]
            self.parent_bone[b] = self.bone_of[p] if p >= 0 else None
        if self.parent_bone.get("Hips", "x") is not None:
            raise UserError("the joint mapped to Hips must be above every other mapped joint")
        if reference_rot is None:
            reference_rot = skeleton.reference_rot
        self.reference_rot = (np.broadcast_to(np.eye(3), (J, 3, 3)).copy() if reference_rot is None
                              else np.asarray(reference_rot, dtype=np.float64).reshape(J, 3, 3))
        self.tpose_world = self._build_tpose()
        self.tpose_local = self._local_from_world(self.tpose_world)
        # the same bones as index arrays, in `self.bones` order, for the per-frame path
        self._bone_joints = np.array([self.joint_of[b] for b in self.bones], dtype=np.int64)
        self._tpose_world_T = np.swapaxes(self.tpose_world[self._bone_joints], -1, -2)
        slot = {b: i for i, b in enumerate(self.bones)}
        self._parent_slots = np.array([slot.get(self.parent_bone[b], i) for i, b in enumerate(self.bones)],
                                      dtype=np.int64)
        self._root_slots = np.array([i for i, b in enumerate(self.bones) if self.parent_bone[b] is None],
                                    dtype=np.int64)

    # ---------------------------------------------------------------- T-pose construction

    def _subtree_bones(self, j: int) -> set[str]:
        out, stack = set(), [j]
        while stack:
            k = stack.pop()
            if self.bone_of[k]:
                out.add(self.bone_of[k])
            stack.extend(self.skeleton.children(k))
        return out

    def _bone_vector(self, j: int) -> np.ndarray | None:
        """The joint's bone in its own frame: towards the child continuing its chain."""
        skel = self.skeleton
        kids = skel.children(j)
        chain = self.bone_of[j] or self._chain_bone(j)
        wanted = _SUCCESSOR.get(chain or "", [])
        pick = None
        if len(kids) == 1:
            pick = kids[0]
        else:
            for succ in wanted:
                pick = next((c for c in kids if succ in self._subtree_bones(c)), None)
                if pick is not None:
                    break
        if pick is not None:
            v = skel.offsets_m[pick]
        elif not kids and skel.end_sites_m[j] is not None:
            v = np.asarray(skel.end_sites_m[j])
        else:
            return None
        return v if np.linalg.norm(v) > 1e-9 else None

    def _chain_bone(self, j: int) -> str | None:
        p = self.skeleton.parents[j]
        while p >= 0:
            if self.bone_of[p]:
                return self.bone_of[p]
            p = self.skeleton.parents[p]
        return None

    def _lateral_frame(self, j: int, left_bone: str, right_bone: str) -> np.ndarray | None:
        """World frame for joint j from its up bone vector and a left-right pair below it."""
        up = self._bone_vector(j)
        if up is None or left_bone not in self.joint_of or right_bone not in self.joint_of:
            return None
        lj, rj = self.joint_of[left_bone], self.joint_of[right_bone]
        pos = self._rest_positions_in(j)
        if lj not in pos or rj not in pos:
            return None
        lateral = pos[lj] - pos[rj]
        if np.linalg.norm(np.cross(up, lateral)) < 1e-6 * np.linalg.norm(lateral) or np.linalg.norm(lateral) < 1e-9:
            return None
        local = rot.frame_from_axes(1, up, 0, lateral)  # columns: local images of world x, y, z
        return local.T

    def _rest_positions_in(self, j: int) -> dict[int, np.ndarray]:
        """Positions of j's descendants in j's frame, with reference rotations below j."""
        skel = self.skeleton
        out = {j: np.zeros(3)}
        frames = {j: np.eye(3)}
        for k in range(j + 1, skel.num_joints):
            p = skel.parents[k]
            if p in out:
                out[k] = out[p] + frames[p] @ skel.offsets_m[k]
                frames[k] = frames[p] @ self.reference_rot[k]
        return out

    def _build_tpose(self) -> np.ndarray:
        skel = self.skeleton
        J = skel.num_joints
        W = np.empty((J, 3, 3))
        hips = self.joint_of["Hips"]
        shoulder_parent = None
        for pair in (("LeftShoulder", "RightShoulder"), ("LeftUpperArm", "RightUpperArm")):
            if all(b in self.joint_of for b in pair):
                pl, pr = (skel.parents[self.joint_of[b]] for b in pair)
                if pl == pr:
                    shoulder_parent = (pl, pair)
                    break
        for j in range(J):
            p = skel.parents[j]
            parent_W = W[p] if p >= 0 else np.eye(3)
            frame = None
            if j == hips:
                frame = self._lateral_frame(j, "LeftUpperLeg", "RightUpperLeg")
            elif shoulder_parent and j == shoulder_parent[0]:
                frame = self._lateral_frame(j, *shoulder_parent[1])
            if frame is not None:
                W[j] = frame
                continue
            Wj = parent_W @ self.reference_rot[j]
            if j < hips and j not in [self.joint_of[b] for b in self.bones]:
                W[j] = Wj  # joints above the hips (Bandai joint_Root): as referenced
                continue
            chain = self.bone_of[j] or self._chain_bone(j)
            target = _target_direction(chain) if chain else None
            bone = self._bone_vector(j)
            if target is not None and bone is not None:
                Wj = rot.rotation_between(Wj @ bone, target) @ Wj
            W[j] = Wj
        return W

    def _local_from_world(self, W: np.ndarray) -> np.ndarray:
        out = np.empty_like(W)
        for j, p in enumerate(self.skeleton.parents):
            out[..., j, :, :] = W[..., j, :, :] if p < 0 else (
                np.swapaxes(W[..., p, :, :], -1, -2) @ W[..., j, :, :])
        return out

    # ---------------------------------------------------------------- public API

    def tpose_local_rot(self) -> np.ndarray:
        """Skeleton-local rotations (J, 3, 3) of the T-pose (streams as identity everywhere)."""
        return self.tpose_local.copy()

    def normalized_world(self, local_rot: np.ndarray) -> dict[str, np.ndarray]:
        """bone -> world rotation matrices (..., 3, 3) in the normalized frame."""
        N = self._normalized_world_stack(local_rot)
        return {b: N[..., i, :, :] for i, b in enumerate(self.bones)}

    def _normalized_world_stack(self, local_rot: np.ndarray) -> np.ndarray:
        """(..., B, 3, 3): N_b = W_b @ Wt_b^T for every bone, in `self.bones` order."""
        local_rot = np.asarray(local_rot, dtype=np.float64)
        W, _ = world_transforms(self.skeleton, local_rot, np.zeros(local_rot.shape[:-1]))
        return W[..., self._bone_joints, :, :] @ self._tpose_world_T

    def normalized_matrix_stack(self, local_rot: np.ndarray) -> np.ndarray:
        """(..., B, 3, 3): each bone's rotation local to its humanoid parent, relative to the
        T-pose (N_parent^T @ N_b; Hips: N_hips), in `self.bones` order."""
        N = self._normalized_world_stack(local_rot)
        out = np.swapaxes(N[..., self._parent_slots, :, :], -1, -2) @ N
        out[..., self._root_slots, :, :] = N[..., self._root_slots, :, :]
        return out

    def to_normalized_matrices(self, local_rot: np.ndarray) -> dict[str, np.ndarray]:
        """bone -> rotation (..., 3, 3) local to its humanoid parent, relative to the T-pose."""
        out = self.normalized_matrix_stack(local_rot)
        return {b: out[..., i, :, :] for i, b in enumerate(self.bones)}

    def to_normalized(self, local_rot: np.ndarray) -> dict[str, np.ndarray]:
        """bone -> quaternions (..., 4) xyzw; local_rot is (F, J, 3, 3) or (J, 3, 3)."""
        q = rot.matrix_to_quat(self.normalized_matrix_stack(local_rot))
        return {b: q[..., i, :] for i, b in enumerate(self.bones)}

    def to_vrm(self, local_rot: np.ndarray) -> dict[str, np.ndarray]:
        """Like `to_normalized`, keyed by VRM 1.0 names (three.js / WebSocket 'humanoid')."""
        return {VRM_NAMES[b]: q for b, q in self.to_normalized(local_rot).items()}

    def tpose_positions_m(self) -> np.ndarray:
        """World joint positions (J, 3) of the T-pose, the lowest joint on the floor (y = 0)."""
        W = self.tpose_world
        P = np.zeros((self.skeleton.num_joints, 3))
        for j, p in enumerate(self.skeleton.parents):
            if p >= 0:
                P[j] = P[p] + W[p] @ self.skeleton.offsets_m[j]
        mapped = [self.joint_of[b] for b in self.bones]
        P[:, 1] -= P[mapped, 1].min()
        P[:, [0, 2]] -= P[self.joint_of["Hips"], [0, 2]]
        return P

    def rest_positions_m(self) -> dict[str, np.ndarray]:
        """bone -> local position (3,) in its parent bone's frame in the T-pose (Hips: from the
        floor below it). Never all zeros, as VMC receivers apply them."""
        P = self.tpose_positions_m()
        out = {}
        for b in self.bones:
            j = self.joint_of[b]
            parent = self.parent_bone[b]
            v = P[j] - (P[self.joint_of[parent]] if parent else np.zeros(3))
            if np.linalg.norm(v) < 1e-4:  # a zero-length bone would collapse the avatar
                v = _UP * 0.01
            out[b] = v
        return out

    def hips_position_m(self, local_rot: np.ndarray, local_pos_m: np.ndarray) -> np.ndarray:
        """World position (..., 3) of the Hips joint (skeleton world = normalized world)."""
        _, P = world_transforms(self.skeleton, local_rot, local_pos_m)
        return P[..., self.joint_of["Hips"], :]


def bridge_upper_chest(bones: list[str], parent_bone: dict[str, str | None],
                       rest_offsets_m: np.ndarray) -> tuple[list[str], np.ndarray, int | None]:
    """A skeleton without UpperChest, sent to avatars that have one (VRoid models, every VRM 0.x rig
    made by VRoid Studio): receivers that apply bone positions (EVMC4U by default) place Neck and the
    shoulders relative to the avatar's UpperChest, so offsets measured from Chest put them one
    UpperChest-length too high. The bridge adds UpperChest after Chest with an identity rotation, at
    half the Chest-to-Neck offset, and takes that half off its children's offsets: the same world
    positions and rotations, on either kind of avatar.

    -> (bones, rest offsets (B', 3), the index where an identity rotation is to be inserted into
    each pose's humanoid rotations, or None when nothing is bridged)."""
    if "Chest" not in bones or "UpperChest" in bones or parent_bone.get("Neck") != "Chest":
        return list(bones), np.asarray(rest_offsets_m), None
    offsets = np.array(rest_offsets_m, dtype=np.float64)
    upper = 0.5 * offsets[bones.index("Neck")]
    for i, b in enumerate(bones):
        if parent_bone.get(b) == "Chest":
            offsets[i] = offsets[i] - upper
    at = bones.index("Chest") + 1
    return (bones[:at] + ["UpperChest"] + bones[at:],
            np.concatenate([offsets[:at], upper[None], offsets[at:]]), at)
