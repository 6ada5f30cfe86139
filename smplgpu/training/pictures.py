"""Pictures of a trained model (the training issue asks for both): the skinning weights
coloured by each vertex's dominant joint, and the size of the pose correctives on the
mesh. Front views of the rest template as points, so a point set (no faces) draws as
well as a mesh; models side by side (e.g. learned and ground truth) share one scale."""
from __future__ import annotations

import numpy as np

from ..core.model import BodyModel


def dominant_joints(model: BodyModel):
    """N: the joint with each vertex's largest skinning weight."""
    return np.argmax(np.asarray(model.weights), axis=1)


def corrective_magnitude(model: BodyModel):
    """N: ‖𝒫_i‖_F per vertex (metres per unit of pose feature, all 9(K−1) features)."""
    return np.linalg.norm(np.asarray(model.posedirs, np.float64).reshape(model.n_verts, -1), axis=1)


def _figure(models, titles, values, cmap, label, vmin, vmax, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(models), figsize=(3.6 * len(models), 3.6), dpi=110, squeeze=False)
    for ax, model, title, value in zip(axes[0], models, titles, values):
        v = np.asarray(model.v_template)
        order = np.argsort(v[:, 2])  # back to front, so the front's points stay on top
        art = ax.scatter(v[order, 0], v[order, 1], c=value[order], cmap=cmap, vmin=vmin, vmax=vmax,
                         s=max(2.0, 4000.0 / len(v)), linewidths=0)
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
        ax.axis("off")
    if label:
        fig.colorbar(art, ax=list(axes[0]), shrink=0.6, label=label)
    fig.savefig(path, format="png", bbox_inches="tight")  # path: a file name or a binary file
    plt.close(fig)


def save_weights_picture(models, titles, path) -> None:
    """PNG of each model's rest template, every vertex coloured by its dominant joint."""
    values = [dominant_joints(m) for m in models]
    k = max(m.n_joints for m in models)
    _figure(models, titles, values, "tab20" if k <= 20 else "gist_ncar", "", 0, k - 1, path)


def save_corrective_picture(models, titles, path) -> None:
    """PNG of each model's rest template coloured by ‖𝒫_i‖_F (mm per unit feature),
    one colour scale for all."""
    values = [corrective_magnitude(m) * 1e3 for m in models]
    top = max(float(v.max()) for v in values) or 1.0
    _figure(models, titles, values, "viridis", "|P_i| (mm per unit pose feature)", 0.0, top, path)
