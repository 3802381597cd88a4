// A user's own VRM avatar (VRM 0.x or 1.0), posed from each pose's `humanoid` field: normalized
// humanoid rotations with VRM 1.0 bone names in three.js axes. three-vrm's normalized bones take
// those rotations relative to a T-pose whatever the model's own rest pose is (its rest-pose
// retargeting), and `vrm.update()` copies them onto the raw bones.
// VRM 0.x models face -Z: VRMUtils.rotateVRM0 turns them around, and their normalized rotations are
// mirrored through that turn, (x, y, z, w) -> (-x, y, -z, w). Root motion: the change of `root` since
// the first pose moves the normalized hips.
// A streamed bone the avatar lacks (chest, upperChest, neck, shoulders are optional) passes its
// rotation on to the avatar's bones below it (foldMissingBones). A new hello resets the pose, so
// bones the new stream no longer sends go back to the rest pose instead of staying frozen.

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { VRMHumanBoneList, VRMHumanBoneParentMap, VRMLoaderPlugin, VRMUtils } from '@pixiv/three-vrm';
import { foldMissingBones, lerp3, slerp } from './poses.js';

export const VRM_BONE_NAMES = new Set(VRMHumanBoneList);

export async function loadVrm(url) {
  const loader = new GLTFLoader();
  loader.register((parser) => new VRMLoaderPlugin(parser));
  const gltf = await loader.loadAsync(url);
  const vrm = gltf.userData.vrm;
  if (!vrm || !vrm.humanoid) throw new Error('the file has no VRM humanoid (is it a .vrm?)');
  VRMUtils.removeUnnecessaryVertices(gltf.scene);
  if (VRMUtils.combineSkeletons) VRMUtils.combineSkeletons(gltf.scene);
  VRMUtils.rotateVRM0(vrm);
  return new VrmAvatar(vrm);
}

export class VrmAvatar {
  constructor(vrm) {
    this.vrm = vrm;
    this.group = vrm.scene;
    this.isVrm0 = vrm.meta && vrm.meta.metaVersion === '0';
    this.name = (vrm.meta && (vrm.meta.name || vrm.meta.title)) || 'VRM';
    const hips = vrm.humanoid.getNormalizedBoneNode('hips');
    this.hipsRest = hips ? hips.position.clone() : null;
    this.rootRef = null;
    this.bones = new Set(VRMHumanBoneList.filter((name) => vrm.humanoid.getNormalizedBoneNode(name)));
  }

  // A new stream (hello): back to the rest pose (every normalized bone at identity, the hips at their
  // rest position), and root motion measured from its first pose.
  resetPose() {
    this.vrm.humanoid.resetNormalizedPose();
    const hips = this.vrm.humanoid.getNormalizedBoneNode('hips');
    if (hips && this.hipsRest) hips.position.copy(this.hipsRest);
    this.rootRef = null;
  }

  // Blend the humanoid rotations of pose messages a -> b by t. Returns the bone names that are not
  // VRM humanoid bones at all (the caller reports them); a bone this avatar lacks passes its rotation
  // on to its bones below (before the VRM 0.x mirror).
  applyPose(a, b, t) {
    const unknown = [];
    const ha = a.humanoid || {};
    const hb = b.humanoid || {};
    const blended = {};
    for (const [name, qb] of Object.entries(hb)) {
      if (VRM_BONE_NAMES.has(name)) blended[name] = slerp(ha[name] || qb, qb, t);
      else unknown.push(name);
    }
    for (const [name, q] of Object.entries(foldMissingBones(blended, this.bones, VRMHumanBoneParentMap))) {
      const node = this.vrm.humanoid.getNormalizedBoneNode(name);
      if (this.isVrm0) node.quaternion.set(-q[0], q[1], -q[2], q[3]);
      else node.quaternion.set(q[0], q[1], q[2], q[3]);
    }
    if (this.hipsRest && a.root && b.root) {
      const root = lerp3(a.root, b.root, t);
      if (!this.rootRef) this.rootRef = root;
      const d = [root[0] - this.rootRef[0], root[1] - this.rootRef[1], root[2] - this.rootRef[2]];
      const hips = this.vrm.humanoid.getNormalizedBoneNode('hips');
      const s = this.isVrm0 ? -1 : 1;
      hips.position.set(this.hipsRest.x + s * d[0], this.hipsRest.y + d[1], this.hipsRest.z + s * d[2]);
    }
    return unknown;
  }

  update(dtS) {
    this.vrm.update(dtS);
  }

  quaternionOf(name) {
    const node = this.vrm.humanoid.getNormalizedBoneNode(name);
    return node ? node.quaternion.toArray() : null;
  }

  rawQuaternionOf(name) {
    const node = this.vrm.humanoid.getRawBoneNode(name);
    return node ? node.quaternion.toArray() : null;
  }

  dispose() {
    this.group.removeFromParent();
    VRMUtils.deepDispose(this.group);
  }
}
