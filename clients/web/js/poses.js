// Pose timing for the viewer: a small jitter buffer that turns 20 Hz pose messages into a smooth
// display-rate playhead, and the quaternion maths to blend between two poses and to pass the rotation
// of a bone an avatar lacks on to the bones below it.
//
// Timeline: each pose has a frame number k; its local due time is base + k * period, where base is the
// smallest (arrival - k * period) over the last `window` arrivals (the least-delayed pose defines the
// clock). The playhead runs `delayFrames` behind that, so network jitter up to that much is hidden.
// Past the newest pose the newest is held (no extrapolation); a frame number that jumps far back or
// forward (a restarted stream) resets the buffer.
// Quaternions are arrays [x, y, z, w], as on the wire.

export class PoseBuffer {
  constructor({ periodMs = 50, delayFrames = 1.5, capacity = 32, window = 40 } = {}) {
    this.periodMs = periodMs;
    this.delayFrames = delayFrames;
    this.capacity = capacity;
    this.window = window;
    this.reset();
  }

  reset() {
    this.frames = [];     // [{frame, pose}], ascending frame
    this.offsets = [];    // arrival - frame * period, ms
    this.baseMs = null;
  }

  get newest() {
    return this.frames.length ? this.frames[this.frames.length - 1] : null;
  }

  push(frame, pose, nowMs) {
    const newest = this.newest;
    if (newest && (frame < newest.frame - this.window || frame > newest.frame + this.window)) {
      this.reset();
    }
    const frames = this.frames;
    if (frames.some((f) => f.frame === frame)) return;
    frames.push({ frame, pose });
    if (frames.length > 1 && frames[frames.length - 2].frame > frame) {
      frames.sort((a, b) => a.frame - b.frame);
    }
    while (frames.length > this.capacity) frames.shift();
    this.offsets.push(nowMs - frame * this.periodMs);
    while (this.offsets.length > this.window) this.offsets.shift();
    this.baseMs = Math.min(...this.offsets);
  }

  // {a, b, t}: blend pose a toward pose b by t in [0, 1]; null before the first pose.
  sample(nowMs) {
    const frames = this.frames;
    if (!frames.length) return null;
    const playhead = (nowMs - this.baseMs) / this.periodMs - this.delayFrames;
    const first = frames[0];
    const last = frames[frames.length - 1];
    if (playhead <= first.frame) return { a: first.pose, b: first.pose, t: 0, frame: first.frame };
    if (playhead >= last.frame) return { a: last.pose, b: last.pose, t: 0, frame: last.frame };
    let i = frames.length - 2;
    while (i > 0 && frames[i].frame > playhead) i -= 1;
    const a = frames[i];
    const b = frames[i + 1];
    return { a: a.pose, b: b.pose, t: (playhead - a.frame) / (b.frame - a.frame), frame: playhead };
  }
}

// Spherical interpolation along the shorter arc; falls back to normalised lerp for near-equal inputs.
export function slerp(a, b, t) {
  let [bx, by, bz, bw] = b;
  let dot = a[0] * bx + a[1] * by + a[2] * bz + a[3] * bw;
  if (dot < 0) {
    dot = -dot; bx = -bx; by = -by; bz = -bz; bw = -bw;
  }
  let wa;
  let wb;
  if (dot > 0.9995) {
    wa = 1 - t;
    wb = t;
  } else {
    const theta = Math.acos(Math.min(1, dot));
    const sin = Math.sin(theta);
    wa = Math.sin((1 - t) * theta) / sin;
    wb = Math.sin(t * theta) / sin;
  }
  const out = [wa * a[0] + wb * bx, wa * a[1] + wb * by, wa * a[2] + wb * bz, wa * a[3] + wb * bw];
  const n = Math.hypot(...out) || 1;
  return out.map((v) => v / n);
}

export function lerp3(a, b, t) {
  return [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t];
}

// a * b (b applied first), quaternions [x, y, z, w]
export function quatMultiply(a, b) {
  const [ax, ay, az, aw] = a;
  const [bx, by, bz, bw] = b;
  return [aw * bx + ax * bw + ay * bz - az * by,
    aw * by - ax * bz + ay * bw + az * bx,
    aw * bz + ax * by - ay * bx + az * bw,
    aw * bw - ax * bx - ay * by - az * bz];
}

// The rotations to give an avatar that lacks some of the streamed bones (chest, upperChest, neck and
// the shoulders are optional in VRM): the rotation of a missing bone M is folded into each bone C below
// it that the avatar has, q_C' = q_M * q_C, so C and everything under it still turn by the right
// amount. Exact for normalized bones (identity rests, world-aligned frames), whose rest offsets do not
// rotate. rotations: {bone: [x,y,z,w]}; present: a Set of the avatar's bones; parentOf: {bone: parent
// bone or null} (three-vrm's VRMHumanBoneParentMap). Returns {bone: [x,y,z,w]} for present bones only:
// those streamed, and those below a streamed missing bone.
export function foldMissingBones(rotations, present, parentOf) {
  const out = {};
  for (const bone of present) {
    let q = rotations[bone] || null;
    for (let p = parentOf[bone]; p && !present.has(p); p = parentOf[p]) {
      if (rotations[p]) q = q ? quatMultiply(rotations[p], q) : rotations[p];
    }
    if (q) out[bone] = q;
  }
  return out;
}
