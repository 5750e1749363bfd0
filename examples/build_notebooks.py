"""Write the example notebooks (outputs stripped) from the cell sources below.

    python examples/build_notebooks.py

The notebooks read ``REGTOOL_SMALL=1`` (set by the tests) to run a small configuration.
"""
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent


class md(str):
    """A markdown cell; plain strings are code cells."""

SETUP = '''import os
from pathlib import Path
import numpy as np
import matplotlib.pyplot as plt
import regtool
SMALL = os.environ.get("REGTOOL_SMALL") == "1"
from regtool.demo import sample_dir
SAMPLES = sample_dir()   # the checkout's data_samples/, else the pairs shipped inside the package'''

NOTEBOOKS = {
    "01_quickstart": [
        md("# 01 Quickstart: register one sample pair\n\nA query and a reference RGB-D view of an "
        "object regtool has never seen, each with its mask. `regtool.register` returns the pose "
        "that maps query-camera points into the reference camera: `p_ref = R @ p_query + t`."),
        SETUP,
        '''from regtool.data.pairs import load_pairs
pair = load_pairs(SAMPLES)[0]
fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
for ax, obs, name in zip(axes, (pair.query, pair.ref), ("query", "reference")):
    ax.imshow(obs.rgb); ax.contour(obs.mask, colors="yellow", linewidths=0.8)
    ax.set_title(f"{name} ({obs.width}x{obs.height})"); ax.set_xlabel("u (pixels)"); ax.set_ylabel("v (pixels)")
plt.show()''',
        '''method = "cvsi" if "cvsi" in regtool.methods() else "fpfh_ransac"
res = regtool.register(pair.query, pair.ref, method=method, refine="point_to_plane")
print(method, "fitness", round(res.fitness, 3), "confidence", round(res.confidence, 3))
print({k: round(v, 3) for k, v in res.timings.items()})
T_query_est = regtool.absolute_pose(res, pair.T_ref_m2c)   # query object pose from the reference's
from regtool.geometry import rotation_error_deg, translation_error
print("rotation error (deg):", round(rotation_error_deg(T_query_est, pair.T_query_m2c), 2),
      " translation error (mm):", round(1000 * translation_error(T_query_est, pair.T_query_m2c), 2))''',
        md("How `cvsi` chose this pose: its 32 distinct learned hypotheses and the poses of the "
        "`vfm_fpfh` and `ppf` backends compete by the render-and-compare verifier (`regtool.verify`: "
        "each view's points moved into the other camera and compared with what it observed); "
        "no ground truth. `probability` is the verifier's calibrated P(right pose); fitness "
        "and coverage are shown beside it. The six best candidates:"),
        '''if "selection_scores" in res.info:
    scores, names = res.info["selection_scores"], res.info["selection_candidates"]
    print("selected:", res.info["selected"])
    for k in np.argsort(scores["total"])[::-1][:6]:
        print(f"{names[k]:12s}", "  ".join(f"{name} {scores[name][k]:.2f}" for name in ("verifier", "probability", "fitness", "coverage")))''',
        md("Green: the ground-truth outline of the object in the query; magenta: the outline under the estimated pose."),
        '''from regtool.viz.overlay import pose_overlay
img = pose_overlay(pair.query.rgb, pair.query.K, pair.model_points, T_query_est, pair.T_query_m2c)
plt.figure(figsize=(5, 4)); plt.imshow(img); plt.xlabel("u (pixels)"); plt.ylabel("v (pixels)")
plt.title("ground truth (green) vs estimate (magenta)"); plt.show()''',
        '''from regtool.viz.figures import correspondence_figure
fig = correspondence_figure(pair.query, pair.ref, res); plt.show()''',
        md("Depth error: the object model rendered at the estimated pose against the measured query depth (the paper's Fig. 5)."),
        '''from regtool._o3d import o3d
from regtool.data.render import render_depth
from regtool.viz.figures import depth_error_figure
mesh = o3d.io.read_triangle_mesh(pair.mesh_path)
rendered = render_depth(mesh, T_query_est, pair.query.K, pair.query.width, pair.query.height)
depth_error_figure(pair.query.depth_m * pair.query.mask, rendered, "measured query depth vs the model at the estimate"); plt.show()''',
    ],
    "02_compare_baselines": [
        md("# 02 Compare baselines\n\n`regtool bench` runs every method on the same pairs and writes a "
        "paper-style table, a per-rotation-bin plot, per-pair errors and a failure gallery."),
        SETUP,
        '''import tempfile
from regtool.eval.bench import BenchSpec, run_bench
methods = ["fpfh_ransac", "ppf_icp"] + (["vfm_fpfh"] if not SMALL else [])
out = Path(tempfile.mkdtemp()) / "report"
spec = BenchSpec(methods=methods, data=str(SAMPLES), n_pairs=3 if SMALL else None, refine=None, seed=0)
report = run_bench(str(SAMPLES), spec, out, progress=False)
print((out / "report.md").read_text()[:3000])''',
        '''from IPython.display import Image, display
display(Image(filename=str(out / "rotation_bins.png")))''',
    ],
    "03_your_own_data": [
        md("# 03 Your own data\n\nFrom PNG files and a camera.json to a pose, and the usual mistakes "
        "regtool catches: the depth scale, BGR or float colour, a transposed K."),
        SETUP,
        '''import json, tempfile, cv2
from regtool.data.pairs import load_pairs
pair = load_pairs(SAMPLES)[0]
folder = Path(tempfile.mkdtemp())
for name, obs in (("query", pair.query), ("ref", pair.ref)):
    cv2.imwrite(str(folder / f"{name}_rgb.png"), cv2.cvtColor(obs.rgb, cv2.COLOR_RGB2BGR))  # OpenCV writes BGR
    cv2.imwrite(str(folder / f"{name}_depth.png"), np.round(obs.depth_m * 1000).astype(np.uint16))  # millimetres
    cv2.imwrite(str(folder / f"{name}_mask.png"), obs.mask.astype(np.uint8) * 255)
    # BOP / SAM-6D camera.json: depth_scale is MILLIMETRES per unit there (1.0 for mm PNGs)
    (folder / f"{name}_camera.json").write_text(json.dumps({"cam_K": obs.K.ravel().tolist(), "depth_scale": 1.0}))
print(sorted(p.name for p in folder.iterdir()))''',
        '''q = regtool.Observation.from_files(rgb=folder / "query_rgb.png", depth=folder / "query_depth.png",
                                   mask=folder / "query_mask.png", K=folder / "query_camera.json")
r = regtool.Observation.from_files(rgb=folder / "ref_rgb.png", depth=folder / "ref_depth.png",
                                   mask=folder / "ref_mask.png", K=folder / "ref_camera.json")
print("depth scale (metres per unit):", q.depth_scale)
res = regtool.register(q, r, method="fpfh_ransac", refine="point_to_plane")
print(res.transformation.round(3))''',
        md("## The usual mistakes, caught\n\n`regtool.InputError` names the field and says what was expected."),
        '''depth_mm = cv2.imread(str(folder / "query_depth.png"), cv2.IMREAD_UNCHANGED)
for label, kwargs in [
    ("Open3D-style depth scale (units per metre)", dict(depth_scale=1000.0)),
    ("float RGB instead of uint8", dict(rgb=q.rgb.astype(np.float32) / 255)),
    ("K transposed", dict(K=q.K.T)),
    ("mask of another image size", dict(mask=q.mask[:-10])),
]:
    args = dict(rgb=q.rgb, depth=depth_mm, K=q.K, mask=q.mask, depth_scale=0.001)
    args.update(kwargs)
    try:
        regtool.Observation(**args)
    except regtool.InputError as exc:
        print(f"{label}:\\n    InputError: {exc}")''',
        md("## No mask? Make one from a 2D box\n\nThe dominant plane is removed and the largest "
        "depth-connected component kept; GrabCut can refine it."),
        '''ys, xs = np.nonzero(q.mask)
box = (xs.min() - 8, ys.min() - 8, xs.max() + 8, ys.max() + 8)
full = regtool.Observation(rgb=q.rgb, depth=depth_mm, K=q.K, depth_scale=0.001)
boxed = full.mask_from_box(box)
iou = (boxed.mask & q.mask).sum() / (boxed.mask | q.mask).sum()
plt.imshow(q.rgb); plt.contour(boxed.mask, colors="magenta"); plt.contour(q.mask, colors="lime")
plt.title(f"mask from a box (magenta) vs ground truth (green): IoU {iou:.2f}")
plt.xlabel("u (pixels)"); plt.ylabel("v (pixels)"); plt.show()''',
    ],
    "04_train_small": [
        md("# 04 Train a small model\n\nA few hundred steps of the `tiny` configuration on pairs "
           "rendered on the fly from procedural training objects (the CPU renderer), then the loss "
           "curve. The same trainer runs the `default` configuration and multi-GPU jobs under torchrun."),
        SETUP,
        '''import csv, tempfile
from regtool.train import load_config, train
steps = 12 if SMALL else 300
out = Path(tempfile.mkdtemp()) / "run"
cfg = load_config("tiny", [f"max_steps={steps}", f"out={out}", "val_every=0", "log_every=1"])
summary = train(cfg, progress=False)
print(summary)''',
        '''rows = list(csv.DictReader(open(out / "train_log.csv")))
steps_logged = [int(r["step"]) for r in rows]
fig, ax = plt.subplots(figsize=(6, 3.5))
for key in ("total", "match_coarse", "overlap_coarse", "ragc_coarse"):
    if key in rows[0]:
        ax.plot(steps_logged, [float(r[key]) for r in rows], label=key)
ax.set_xlabel("step"); ax.set_ylabel("loss (dimensionless)"); ax.set_title("training losses, tiny config")
ax.legend(); plt.show()''',
    ],
    "05_attention": [
        md("# 05 What cross-view attention looks at\n\nThe shipped model's CVSI attention from one "
           "query token to the reference tokens (like the paper's Fig. 7), and the intra-view token "
           "similarity before and after CVSI (Fig. 9)."),
        SETUP,
        '''from regtool.backends.cvsi import resolve_weights
from regtool.data.pairs import load_pairs
from regtool.models.model import load_checkpoint
from regtool.preprocess import prepare_pair
from regtool.viz.attention import cvsi_token_maps
from regtool.viz.figures import attention_figure, token_similarity_figure
model = load_checkpoint(resolve_weights(None))
pair = load_pairs(SAMPLES)[0]
query_view, ref_view = prepare_pair(pair.query, pair.ref)
maps = cvsi_token_maps(model, query_view, ref_view)
h, w = maps["grid"]
index = (h // 2) * w + w // 2          # the token at the centre of the query crop
print("token grid", maps["grid"], "tokens", maps["before_q"].shape)''',
        '''fig, axes = plt.subplots(1, 1, figsize=(4, 4))
axes.imshow(maps["crop_q"]); s = maps["crop_q"].shape[0] / w
axes.plot((index % w + 0.5) * s, (index // w + 0.5) * s, "c+", ms=16, mew=3)
axes.set_title("query crop and the chosen token"); axes.set_xlabel("u (crop pixels)"); axes.set_ylabel("v (crop pixels)")
plt.show()
attention_figure(maps["attention_q_to_r"][index], maps["grid"], maps["crop_r"]); plt.show()''',
        '''token_similarity_figure(maps["before_q"], maps["after_q"], maps["grid"], index, maps["crop_q"]); plt.show()''',
    ],
}


def build(names=None):
    for name, cells in NOTEBOOKS.items():
        if names and name not in names:
            continue
        nb = new_notebook()
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nb.cells = [new_markdown_cell(c) if isinstance(c, md) else new_code_cell(c) for c in cells]
        for i, cell in enumerate(nb.cells):      # stable ids: a rebuild changes only edited cells
            cell["id"] = f"{name[:2]}-{i:02d}"
        path = HERE / "notebooks" / f"{name}.ipynb"
        nbformat.write(nb, path)
        print("wrote", path)


if __name__ == "__main__":
    build()
