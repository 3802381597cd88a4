"""The motion feature extractor behind FGD (Fréchet Gesture Distance, Yoon et al. 2020).

A small 1-D convolutional autoencoder over short windows of FK joint positions, trained on the
dataset's TRAINING split motion only (so no test clip leaks into the measure). The feature of a
window is the encoder's latent vector; FGD is the Fréchet distance between the Gaussians fitted
to the features of generated and of ground-truth windows (metrics.frechet_distance).

Conventions of this module:

- Input motion is world joint positions `pos_m` (F, J, 3) in metres at the model's 20 fps, from
  the checkpoint skeleton's FK (pipeline.PoseDecoder), so ground truth and generated motion go
  through the same skeleton, template and FK.
- A window is WINDOW_FRAMES = 34 consecutive frames (1.7 s), flattened per frame to J*3 values and
  normalised by the training data's per-value mean and std (std floored at STD_FLOOR_M).
  Windows start every `stride` frames; a clip shorter than a window is padded by holding its last
  frame, so every clip gives at least one window.
- The extractor file (torch, readable with weights_only=True) holds the weights as tensors and
  everything else as plain values, plus a `key` that says what it was trained on: a stale file
  (other skeleton, other training clips, other version) is retrained, never silently reused.
"""
from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bodyformer.model.errors import UserError
from bodyformer.model.files import atomic_output

FORMAT = "bodyformer-fgd-extractor"
VERSION = 1
WINDOW_FRAMES = 34
LATENT_DIM = 32
HIDDEN = 64
TRAIN_STRIDE_FRAMES = 2
EVAL_STRIDE_FRAMES = 4
STD_FLOOR_M = 0.01
DEFAULT_STEPS = 1200
BATCH = 128


# The upper body, the part speech drives (Yoon et al. 2020 defined FGD on upper-body poses): these
# humanoid bones, as positions relative to the Hips in the Hips' own frame, so a clip's stance (the
# hips' rotation, the legs) does not enter the feature.
UPPER_BODY_BONES = ("Spine", "Chest", "UpperChest", "Neck", "Head",
                    "LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand",
                    "RightShoulder", "RightUpperArm", "RightLowerArm", "RightHand")


def upper_body_in_hips_frame(pos_m: np.ndarray, local_rot: np.ndarray, parents, hips: int,
                             upper: list[int]) -> np.ndarray:
    """(F, len(upper), 3): the `upper` joints' world positions minus the hips', rotated into the hips'
    frame (the hips' world rotation is the product of the local rotations from the root down)."""
    chain = [hips]
    while parents[chain[-1]] >= 0:
        chain.append(parents[chain[-1]])
    rot = np.broadcast_to(np.eye(3), (len(pos_m), 3, 3))
    for j in reversed(chain):
        rot = rot @ local_rot[:, j]
    rel = pos_m[:, upper] - pos_m[:, hips:hips + 1]
    return np.einsum("fij,fki->fkj", rot, rel)


def motion_windows(pos_m: np.ndarray, window: int = WINDOW_FRAMES, stride: int = EVAL_STRIDE_FRAMES) -> np.ndarray:
    """(F, J, 3) positions -> (N, window, J*3) windows starting every `stride` frames."""
    pos = np.asarray(pos_m, np.float32)
    flat = pos.reshape(len(pos), -1)
    if len(flat) == 0:
        raise ValueError("no frames")
    if len(flat) < window:
        flat = np.concatenate([flat, np.repeat(flat[-1:], window - len(flat), axis=0)])
    starts = np.arange(0, len(flat) - window + 1, stride)
    return np.stack([flat[s:s + window] for s in starts])


def _build_network(n_values: int):
    """(encoder, decoder) torch modules: windows (B, window, n_values) <-> latents (B, LATENT_DIM)."""
    import torch.nn as nn

    down = WINDOW_FRAMES // 4  # two stride-2 convolutions: 34 -> 17 -> 8
    encoder = nn.Sequential(
        nn.Conv1d(n_values, HIDDEN, 5, padding=2), nn.LeakyReLU(0.2),
        nn.Conv1d(HIDDEN, HIDDEN, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
        nn.Conv1d(HIDDEN, 64, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
        nn.Flatten(), nn.Linear(64 * down, LATENT_DIM))
    decoder = nn.Sequential(
        nn.Linear(LATENT_DIM, 256), nn.LeakyReLU(0.2),
        nn.Linear(256, 256), nn.LeakyReLU(0.2),
        nn.Linear(256, WINDOW_FRAMES * n_values))
    return encoder, decoder


@dataclass
class MotionFeatureExtractor:
    encoder: object            # torch module: (B, n_values, window) -> (B, LATENT_DIM)
    mean: np.ndarray           # (n_values,) training mean per flattened joint coordinate
    std: np.ndarray            # (n_values,) training std, floored
    key: str                   # what it was trained on (see training_key)
    info: dict                 # plain: steps, windows, final reconstruction loss, ...

    @property
    def n_values(self) -> int:
        return int(self.mean.shape[0])

    def features(self, pos_m: np.ndarray, stride: int = EVAL_STRIDE_FRAMES) -> np.ndarray:
        """(N, LATENT_DIM) float64 features of the windows of one clip's positions (F, J, 3)."""
        import torch

        win = motion_windows(pos_m, stride=stride)
        if win.shape[-1] != self.n_values:
            raise UserError(f"the FGD extractor was trained on {self.n_values // 3} joints but this motion has "
                            f"{win.shape[-1] // 3}; retrain it (delete the extractor file or pass another --extractor)")
        x = torch.from_numpy(((win - self.mean) / self.std).astype(np.float32)).transpose(1, 2)
        self.encoder.eval()
        with torch.no_grad():
            out = [self.encoder(x[i:i + 512]) for i in range(0, len(x), 512)]
        return torch.cat(out).numpy().astype(np.float64)

    def save(self, path: Path) -> None:
        import torch

        path = Path(path)
        state = {"format": FORMAT, "version": VERSION, "key": self.key, "n_values": self.n_values,
                 "window_frames": WINDOW_FRAMES, "latent_dim": LATENT_DIM, "info": dict(self.info),
                 "mean": torch.from_numpy(self.mean.astype(np.float32)),
                 "std": torch.from_numpy(self.std.astype(np.float32)),
                 "encoder": {k: v.detach().cpu().clone() for k, v in self.encoder.state_dict().items()}}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_output(path, "wb") as f:
                torch.save(state, f)
        except OSError as exc:
            raise UserError(f"cannot write the FGD extractor to {path} ({exc.strerror}); "
                            "pass --extractor FILE in a writable folder") from None


def load_extractor(path: Path) -> MotionFeatureExtractor:
    """Read an extractor file; UserError if it is not one."""
    import torch

    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        raise UserError(f"{path} is not a readable FGD extractor ({type(exc).__name__}); delete it to retrain") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != VERSION:
        raise UserError(f"{path} is not a bodyformer FGD extractor (version {VERSION}); delete it to retrain")
    encoder, _ = _build_network(int(state["n_values"]))
    try:
        encoder.load_state_dict(state["encoder"])
    except (RuntimeError, KeyError) as exc:
        raise UserError(f"{path} holds weights of another shape ({exc.__class__.__name__}); delete it to retrain") from None
    encoder.eval()
    return MotionFeatureExtractor(encoder, state["mean"].numpy().astype(np.float64),
                                  state["std"].numpy().astype(np.float64), str(state["key"]), dict(state["info"]))


def training_key(skeleton: dict, clip_ids: list[str], steps: int, view: str = "full") -> str:
    """A digest of what an extractor is trained on: skeleton, training clips (names, sizes, mtimes),
    steps, and the view of the body ("full": every joint in world space; "upper": upper_body_in_hips_frame)."""
    h = hashlib.sha256()
    h.update(f"{FORMAT} v{VERSION} w{WINDOW_FRAMES} z{LATENT_DIM} steps{steps}".encode())
    if view != "full":
        h.update(f"view {view}".encode())
    h.update(json.dumps({k: skeleton.get(k) for k in ("names", "parents", "offsets_m", "predicted_joints",
                                                       "units_m")}, sort_keys=True).encode())
    for cid in sorted(clip_ids):
        h.update(cid.encode())
    return h.hexdigest()[:32]


def train_extractor(train_pos_m: list[np.ndarray], key: str, steps: int = DEFAULT_STEPS, seed: int = 0,
                    progress: bool = True) -> MotionFeatureExtractor:
    """Train the autoencoder on the windows of the training clips' positions (each (F, J, 3))."""
    import torch
    from tqdm import tqdm

    if not train_pos_m:
        raise UserError("the dataset has no training clips to train the FGD extractor on")
    windows = np.concatenate([motion_windows(p, stride=TRAIN_STRIDE_FRAMES) for p in train_pos_m])
    mean = windows.reshape(-1, windows.shape[-1]).mean(0).astype(np.float64)
    std = np.maximum(windows.reshape(-1, windows.shape[-1]).std(0), STD_FLOOR_M).astype(np.float64)
    data = torch.from_numpy(((windows - mean) / std).astype(np.float32)).transpose(1, 2).contiguous()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    encoder, decoder = _build_network(windows.shape[-1])
    params = list(encoder.parameters()) + list(decoder.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    loss_val = float("nan")
    bar = tqdm(range(steps), desc="fgd extractor", unit="step", disable=not progress, file=sys.stderr,
               leave=False)
    for _ in bar:
        idx = torch.randint(0, len(data), (min(BATCH, len(data)),), generator=gen)
        x = data[idx]
        recon = decoder(encoder(x)).view(x.shape[0], x.shape[2], x.shape[1]).transpose(1, 2)
        loss = torch.nn.functional.smooth_l1_loss(recon, x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        loss_val = float(loss.detach())
    bar.close()
    encoder.eval()
    info = {"steps": int(steps), "windows": int(len(windows)), "train_clips": len(train_pos_m),
            "recon_loss": loss_val, "seed": int(seed)}
    return MotionFeatureExtractor(encoder, mean, std, key, info)
