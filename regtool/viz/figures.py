"""Matplotlib figures of what a registration did (Agg backend; every axis labelled with units).

- correspondence_figure: query and reference images side by side, matched points joined by
  lines coloured by their residual after the estimated pose (geometric consistency).
- depth_error_figure: |rendered - measured| depth of the query under a pose, as a heatmap in mm.
- token_similarity_figure: intra-view cosine similarity of one token to all others, before and
  after CVSI.
- attention_figure: CVSI attention of one query token over the reference tokens.
"""
from __future__ import annotations

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def correspondence_residuals(query_points: np.ndarray, ref_points: np.ndarray,
                             correspondences: np.ndarray, T_ref_from_query: np.ndarray) -> np.ndarray:
    """(K,) metres: ||T p_q - p_r|| for each correspondence (K, 2) into the (N, 3) point sets."""
    from regtool.geometry import transform_points

    if len(correspondences) == 0:
        return np.zeros(0)
    p_q = transform_points(T_ref_from_query, query_points[correspondences[:, 0]])
    return np.linalg.norm(p_q - ref_points[correspondences[:, 1]], axis=1)


def correspondence_figure(query, ref, result, max_lines: int = 150, inlier_m: float | None = None,
                          seed: int = 0):
    """Side-by-side query | reference RGB with up to max_lines correspondences of a
    RegistrationResult, green when the residual is below inlier_m (default: the result's fitness
    threshold), red otherwise. Returns the matplotlib Figure."""
    from regtool.viz.overlay import grey_rgb, project_points

    plt = _plt()
    corr = result.correspondences
    res_m = correspondence_residuals(result.query_points, result.ref_points, corr, result.transformation)
    thr = inlier_m or result.info.get("fitness_threshold", 0.01)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(corr), size=min(max_lines, len(corr)), replace=False) if len(corr) else []
    img_q, img_r = grey_rgb(query), grey_rgb(ref)
    H = max(img_q.shape[0], img_r.shape[0])
    canvas = np.zeros((H, img_q.shape[1] + img_r.shape[1], 3), np.uint8)
    canvas[:img_q.shape[0], :img_q.shape[1]] = img_q
    canvas[:img_r.shape[0], img_q.shape[1]:] = img_r
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.imshow(canvas)
    if len(pick):
        uv_q = project_points(result.query_points[corr[pick, 0]], query.K)
        uv_r = project_points(result.ref_points[corr[pick, 1]], ref.K) + [img_q.shape[1], 0]
        for a, b, r in zip(uv_q, uv_r, res_m[pick]):
            ax.plot([a[0], b[0]], [a[1], b[1]], color="lime" if r < thr else "red", lw=0.7, alpha=0.8)
    n_in = int((res_m < thr).sum())
    ax.set_title(f"{result.method}: {n_in}/{len(corr)} correspondences within {1000 * thr:.1f} mm "
                 "(green) after the estimated pose")
    ax.set_xlabel("u (pixels; query | reference)")
    ax.set_ylabel("v (pixels)")
    fig.tight_layout()
    return fig


def depth_error_figure(measured_depth_m: np.ndarray, rendered_depth_m: np.ndarray, title: str = ""):
    """Heatmap of |rendered - measured| depth in mm where both are valid (the paper's Fig. 5)."""
    plt = _plt()
    both = (measured_depth_m > 0) & (rendered_depth_m > 0)
    err = np.where(both, np.abs(rendered_depth_m - measured_depth_m) * 1000.0, np.nan)
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(err, cmap="inferno", vmin=0, vmax=np.nanpercentile(err, 99) if both.any() else 1)
    fig.colorbar(im, ax=ax, label="|depth error| (mm)")
    ax.set_xlabel("u (pixels)")
    ax.set_ylabel("v (pixels)")
    ax.set_title(title or "depth error of the pose")
    fig.tight_layout()
    return fig


def cosine_similarity_map(tokens: np.ndarray, index: int) -> np.ndarray:
    """tokens (M, C) -> (M,) cosine similarity of token ``index`` to every token."""
    t = tokens / np.maximum(np.linalg.norm(tokens, axis=1, keepdims=True), 1e-12)
    return t @ t[index]


def token_similarity_figure(tokens_before: np.ndarray, tokens_after: np.ndarray, grid: tuple[int, int],
                            index: int, crop_rgb: np.ndarray | None = None):
    """Intra-view similarity of token ``index`` (row-major in the (h, w) grid) to all tokens of the
    same view, before and after CVSI (the paper's Fig. 9). tokens_* (M, C) with M = h * w."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3 if crop_rgb is not None else 2, figsize=(11, 3.6))
    panels = []
    if crop_rgb is not None:
        panels.append(("input crop", crop_rgb, None))
    panels += [("before CVSI", cosine_similarity_map(tokens_before, index).reshape(grid), (-1, 1)),
               ("after CVSI", cosine_similarity_map(tokens_after, index).reshape(grid), (-1, 1))]
    r, c = divmod(index, grid[1])
    for ax, (title, img, lim) in zip(np.atleast_1d(axes), panels):
        if lim is None:
            ax.imshow(img)
            scale = img.shape[1] / grid[1]
            ax.plot((c + 0.5) * scale, (r + 0.5) * scale, "c+", ms=14, mew=2)
        else:
            im = ax.imshow(img, cmap="coolwarm", vmin=lim[0], vmax=lim[1])
            ax.plot(c, r, "k+", ms=14, mew=2)
            fig.colorbar(im, ax=ax, label="cosine similarity")
        ax.set_title(title)
        ax.set_xlabel("token column")
        ax.set_ylabel("token row")
    fig.tight_layout()
    return fig


def attention_figure(attention: np.ndarray, grid_ref: tuple[int, int], ref_crop_rgb: np.ndarray | None = None,
                     title: str = "CVSI attention of one query token over the reference"):
    """attention (M_ref,) weights of one query token (mean over heads) on the reference's (h, w)
    token grid, drawn over the reference crop when given (the paper's Fig. 7)."""
    plt = _plt()
    att = np.asarray(attention).reshape(grid_ref)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    if ref_crop_rgb is not None:
        import cv2

        ax.imshow(ref_crop_rgb)
        up = cv2.resize(att.astype(np.float32), ref_crop_rgb.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        im = ax.imshow(up, cmap="jet", alpha=0.5)
        ax.set_xlabel("u (crop pixels)")
        ax.set_ylabel("v (crop pixels)")
    else:
        im = ax.imshow(att, cmap="jet")
        ax.set_xlabel("token column")
        ax.set_ylabel("token row")
    fig.colorbar(im, ax=ax, label="attention weight")
    ax.set_title(title)
    fig.tight_layout()
    return fig
