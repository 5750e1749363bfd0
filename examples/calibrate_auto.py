"""Fit the calibration of method "auto" from `regtool bench` runs on VALIDATION pairs.

    regtool bench --data view-pairs --methods vfm_fpfh --pairs 40 --out reports/cal_vp ...
    regtool bench --data view-pairs --methods cvsi --options '{"cvsi": {"pool": null}}' ...
    python examples/calibrate_auto.py --cvsi reports/cal_cvsi --vfm reports/cal_vfm \
        --out regtool/weights/auto_calibration.json

Success = MSSD < 0.1 x diameter. Per method, the raw score is whichever of the backend's
confidence and the pose's fitness (at 2% of the reference extent, recorded by the bench) ranks
successes better (AUROC) on these pairs; the isotonic map of that score to the success rate is
fitted and stored with both AUROCs. Several folders per method (e.g. mild + challenging pairs)
are pooled.
"""
import argparse
import json
from pathlib import Path

from regtool.eval.bench import is_success, load_records
from regtool.eval.calibration import fit_feature_calibration


def records_of(dirs, method):
    rows = []
    for d in dirs:
        rows += [r for r in load_records(d)[0] if r["method"] == method and r["status"] == "ok"]
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cvsi", nargs="+", required=True, help="bench folders with method cvsi (pool=None)")
    ap.add_argument("--vfm", nargs="+", required=True, help="bench folders with method vfm_fpfh")
    ap.add_argument("--out", default="regtool/weights/auto_calibration.json")
    args = ap.parse_args()
    out = {"success": "MSSD < 0.1 x diameter", "fitted_on": {}}
    for name, dirs in (("cvsi", args.cvsi), ("vfm_fpfh", args.vfm)):
        rows = records_of(dirs, name)
        out[name] = fit_feature_calibration(rows, [is_success(r) for r in rows])
        out["fitted_on"][name] = [str(d) for d in dirs]
        a = out[name]["auroc_by_feature"]
        print(f"{name}: {len(rows)} pairs, success {out[name]['success_rate']:.3f}, AUROC confidence "
              f"{a['confidence']:.3f}, fitness {a['fitness']:.3f}: calibrating {out[name]['feature']}")
    Path(args.out).write_text(json.dumps(out, indent=1))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
