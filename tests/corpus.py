"""A generated AMASS-style corpus: varied lengths and frame rates, both genders,
SMPL-H poses (T×156) with 16 betas, and a few broken files."""
import os

import numpy as np


def write_corpus(root, n_sequences, seed=0, max_frames=40, broken=True):
    """Writes sequences under root/subject_k/; returns {path: (frames, fps)} of the good ones."""
    rng = np.random.default_rng(seed)
    good = {}
    for i in range(n_sequences):
        folder = os.path.join(root, f"subject_{i % 7}")
        os.makedirs(folder, exist_ok=True)
        frames = int(rng.integers(1, max_frames))
        fps = float(rng.choice([30.0, 60.0, 100.0, 120.0]))
        gender = ["male", "female"][i % 2]
        path = os.path.join(folder, f"seq_{i:04d}_poses.npz")
        np.savez(path, poses=rng.normal(0, 0.4, (frames, 156)), trans=rng.normal(0, 1, (frames, 3)),
                 betas=rng.normal(0, 1, 16), gender=np.array(gender.encode() if i % 3 else gender),
                 mocap_framerate=np.array(fps))
        good[path] = (frames, fps)
    if broken:
        bad = os.path.join(root, "broken")
        os.makedirs(bad, exist_ok=True)
        with open(os.path.join(bad, "truncated.npz"), "wb") as f:
            f.write(b"PK\x03\x04" + bytes(50))
        np.savez(os.path.join(bad, "nan.npz"), poses=np.full((5, 156), np.nan), trans=np.zeros((5, 3)),
                 mocap_framerate=np.array(30.0))
        np.savez(os.path.join(bad, "empty.npz"), poses=np.zeros((0, 156)), trans=np.zeros((0, 3)),
                 mocap_framerate=np.array(30.0))
        np.savez(os.path.join(bad, "nokeys.npz"), something=np.zeros(3))
        np.savez(os.path.join(bad, "width.npz"), poses=np.zeros((4, 100)), trans=np.zeros((4, 3)))
        # AMASS keeps each subject's shape here; it is not a sequence and is not reported
        np.savez(os.path.join(root, "subject_0", "shape.npz"), betas=np.zeros(16), gender=np.array("male"))
    return good
