"""What real depth does to an object, measured against its ground-truth render, next to what the
simulated sensor (``SensorConfig``) does to the same render.

    python examples/real_sensor_study.py --frames data_samples/real/ycbv_000629,data_samples/real/ycbv_000001 \
        --out reports/sensor_study [--config real_like] [--sim-seeds 8] [--figure docs/figures/sensor_residuals.png]
    python examples/real_sensor_study.py --config real_capture --sim-seeds 4 --out reports/sensor_study_pairs \
        --frames "$(ls -d data_samples/real/ycbv_000629 data_samples/real/ycbv_000001 data_samples/real/ycbv_pairs/*/ | paste -sd,)"

For every object of a real frame with a mesh, the frame's meshes are rendered at their
ground-truth poses (z-buffered together, so objects occlude each other as in the image) and the
object's front-most silhouette S is split into its 2-pixel rim E and its interior I. Measured
on the real depth, and on the simulated one (the render inside S composited over the real depth
outside it, then ``apply_depth_effects`` with the chosen config; the mean over --sim-seeds draws):

  missing_interior / missing_rim   fraction of I / E pixels without depth
  sigma_mm                         robust std (1.4826 MAD) of real - render over valid I pixels
  bias_mm                          median of real - render over valid I pixels
  outliers_interior                fraction of valid I pixels off the render by > 2 cm
  flying_rim                       fraction of valid E pixels off the render by > 1 cm
  corr_1px / corr_3px / corr_10px  correlation of the I residual with itself 1 / 3 / 10 px to the right
                                   (near 1 at 10 px: a smooth, per-capture distortion of the depth)
  missing_at_1..4px                fraction of silhouette pixels 1, 2, 3, 4 px from its border without depth
  shift_px                         max(|du|, |dv|) of the integer shift (du, dv) of the depth image,
                                   |du|, |dv| <= 4, that brings it closest to the render (mean
                                   truncated residual): depth-to-colour misalignment plus pose error

The frames' folders are those ``regtool.data.real_query.load_real_scene`` reads (a ``mesh`` path
in scene.json, as data_samples/real/ycbv_pairs has, or models/NAME.ply). Below the per-object
rows, a summary gives per depth kind the mean of each measure and the spread (std) of bias_mm over
the objects: the spread is what one capture's depth offset adds against another's.

Writes OUT/sensor_study.md (one table) and, with --figure, a PNG of the residual images.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from regtool.data.mesh_sources import load_mesh
from regtool.data.real_query import load_real_scene
from regtool.data.render import render_depth
from regtool.data.sensor import SensorConfig, apply_depth_effects

RIM_PX = 2
SHIFT_RANGE_PX = 4


def frame_renders(frame: dict) -> tuple[np.ndarray, list[np.ndarray]]:
    """The frame's meshes at their poses -> (z-buffered depth (H, W) m, [front-most silhouette per object])."""
    H, W = frame["depth"].shape
    depths = []
    for obj in frame["objects"]:
        d = render_depth(load_mesh(obj.mesh_path, units="m"), obj.T_m2c, frame["K"], W, H).astype(np.float64)
        depths.append(np.where(d > 0, d, np.inf))
    z = np.min(depths, axis=0)
    silhouettes = [np.isfinite(d) & (d <= z) for d in depths]
    return np.where(np.isfinite(z), z, 0.0), silhouettes


def residual_stats(depth: np.ndarray, render: np.ndarray, silhouette: np.ndarray) -> dict:
    """depth, render (H, W) metres (0 = missing), silhouette (H, W) bool -> the measures above."""
    kernel = np.ones((2 * RIM_PX + 1,) * 2, np.uint8)
    interior = cv2.erode(silhouette.astype(np.uint8), kernel).astype(bool)
    rim = silhouette & ~interior
    valid = depth > 0
    r = np.where(valid, depth - render, np.nan)
    ri = r[interior & valid]
    centred = np.where(interior & valid, r - np.nanmedian(ri), np.nan)

    def corr(lag):
        a, b = centred[:, :-lag].ravel(), centred[:, lag:].ravel()
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() <= 10 or a[ok].std() == 0 or b[ok].std() == 0:
            return float("nan")
        return float(np.corrcoef(a[ok], b[ok])[0, 1])

    best, shift = np.inf, (0, 0)
    shifts = sorted(((du, dv) for du in range(-SHIFT_RANGE_PX, SHIFT_RANGE_PX + 1)
                     for dv in range(-SHIFT_RANGE_PX, SHIFT_RANGE_PX + 1)), key=lambda s: max(abs(s[0]), abs(s[1])))
    for du, dv in shifts:   # the smallest shift wins ties
        moved = np.roll(np.roll(depth, dv, axis=0), du, axis=1)
        ok = silhouette & (moved > 0)
        cost = np.minimum(np.abs(moved[ok] - render[ok]), 0.02).mean() if ok.any() else np.inf
        if cost < best - 1e-12:
            best, shift = cost, (du, dv)
    good_rim = r[rim & valid]
    dist = cv2.distanceTransform(silhouette.astype(np.uint8), cv2.DIST_L1, 3)
    ring = {f"missing_at_{d}px": float(1.0 - valid[silhouette & (dist == d)].mean()) for d in (1, 2, 3, 4)}
    return {**ring,"pixels": int(silhouette.sum()),
            "missing_interior": float(1.0 - valid[interior].mean()), "missing_rim": float(1.0 - valid[rim].mean()),
            "sigma_mm": float(1482.6 * np.median(np.abs(ri - np.median(ri)))), "bias_mm": float(1000 * np.median(ri)),
            "outliers_interior": float((np.abs(ri) > 0.02).mean()),
            "flying_rim": float((np.abs(good_rim) > 0.01).mean()) if len(good_rim) else float("nan"),
            "corr_1px": corr(1), "corr_3px": corr(3), "corr_10px": corr(10), "shift_px": float(max(abs(shift[0]), abs(shift[1])))}


def simulated_depth(frame: dict, render: np.ndarray, silhouette: np.ndarray, cfg: SensorConfig,
                    rng: np.random.Generator) -> np.ndarray:
    """The render inside the silhouette over the real depth outside it, through the sensor model (m)."""
    real = frame["depth"].astype(np.float64) * frame["depth_scale"]
    clean = np.where(silhouette, render, real)
    return apply_depth_effects(clean, rng, cfg, rgb=frame["rgb"]).astype(np.float64)


def study(frames: list[str], cfg: SensorConfig, sim_seeds: int) -> list[dict]:
    rows = []
    for folder in frames:
        frame = load_real_scene(folder)
        render, silhouettes = frame_renders(frame)
        real = frame["depth"].astype(np.float64) * frame["depth_scale"]
        for obj, sil in zip(frame["objects"], silhouettes):
            real_stats = residual_stats(real, render, sil)
            sims = [residual_stats(simulated_depth(frame, render, sil, cfg, np.random.default_rng([s, 5])), render, sil)
                    for s in range(sim_seeds)]
            sim_stats = {k: float(np.nanmean([s[k] for s in sims])) for k in real_stats}
            rows.append({"frame": Path(folder).name, "object": obj.name, "real": real_stats, "simulated": sim_stats,
                         "_images": (real, simulated_depth(frame, render, sil, cfg, np.random.default_rng([0, 5])),
                                     render, sil)})
    return rows


COLUMNS = ("missing_interior", "missing_at_1px", "missing_at_2px", "missing_at_3px", "missing_at_4px",
           "sigma_mm", "bias_mm", "outliers_interior", "flying_rim", "corr_3px", "corr_10px", "shift_px")


def _cells(values) -> str:
    return " | ".join(f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}" for v in values)


def table(rows: list[dict]) -> str:
    lines = ["| frame | object | depth | " + " | ".join(COLUMNS) + " |", "|---|---|---|" + "---|" * len(COLUMNS)]
    for row in rows:
        for kind in ("real", "simulated"):
            lines.append(f"| {row['frame']} | {row['object']} | {kind} | " + _cells(row[kind][c] for c in COLUMNS) + " |")
    if len(rows) > 1:
        for kind in ("real", "simulated"):
            means = [float(np.nanmean([r[kind][c] for r in rows])) for c in COLUMNS]
            lines.append(f"| mean | {len(rows)} objects | {kind} | " + _cells(means) + " |")
        for kind in ("real", "simulated"):
            spread = float(np.std([r[kind]["bias_mm"] for r in rows]))
            cells = [f"{spread:.2f}" if c == "bias_mm" else "" for c in COLUMNS]
            lines.append(f"| std of bias_mm | {len(rows)} objects | {kind} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(6.5, 3.2 * len(rows)), squeeze=False)
    for ax_row, row in zip(axes, rows):
        real, sim, render, sil = row["_images"]
        ys, xs = np.nonzero(sil)
        box = (slice(max(ys.min() - 8, 0), ys.max() + 9), slice(max(xs.min() - 8, 0), xs.max() + 9))
        for ax, depth, name in ((ax_row[0], real, "real"), (ax_row[1], sim, "simulated")):
            res = np.where(sil & (depth > 0), 1000 * (depth - render), np.nan)
            img = np.ma.masked_invalid(res[box])
            cmap = plt.get_cmap("coolwarm").copy()
            cmap.set_bad("white")
            handle = ax.imshow(np.where(sil[box], img, np.nan), cmap=cmap, vmin=-15, vmax=15)
            ax.imshow(np.ma.masked_where(~(sil[box] & (depth[box] <= 0)), np.ones(sil[box].shape)),
                      cmap="Greys", vmin=0, vmax=1, alpha=1.0)
            ax.set_title(f"{row['object']}: {name}", fontsize=9)
            ax.axis("off")
        fig.colorbar(handle, ax=ax_row.tolist(), shrink=0.8, label="mm")
    fig.suptitle("depth minus ground-truth render inside the silhouette (black: no depth)", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", required=True, help="comma-separated real frame folders (scene.json + meshes)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--config", default="real_like", choices=["real_like", "real_capture", "default"],
                        help="SensorConfig constructor: real_like (the real-like protocol's query), real_capture "
                             "(both views of the real-reference protocol) or default")
    parser.add_argument("--sim-seeds", type=int, default=8)
    parser.add_argument("--figure", default=None, help="PNG path for the residual images")
    args = parser.parse_args(argv)
    cfg = {"real_like": SensorConfig.real_like, "real_capture": SensorConfig.real_capture,
           "default": SensorConfig}[args.config]()
    rows = study([f for f in args.frames.split(",") if f], cfg, args.sim_seeds)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = f"# Real vs simulated ({args.config}) depth against the ground-truth render\n\n{table(rows)}\n"
    (out / "sensor_study.md").write_text(text)
    (out / "sensor_study.json").write_text(json.dumps([{k: v for k, v in r.items() if k != "_images"} for r in rows],
                                                      indent=1))
    if args.figure:
        figure(rows, Path(args.figure))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
