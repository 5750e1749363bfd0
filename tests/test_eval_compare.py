import numpy as np
import pytest

from regtool.eval.compare import pair_ar, paired_bootstrap


def test_pair_ar_of_a_hand_worked_record():
    # MSSD 0.12 d: below 8 of the 10 thresholds 0.05..0.5 (0.15 ... 0.5) -> 0.8
    # MSPD 12 px at 320 px width -> 24 px at 640: below 6 of 5..50 (25 ... 50) -> 0.6
    rec = {"errors": {"mssd": 0.012, "mspd": 12.0}, "diameter": 0.1, "image_width": 320}
    assert pair_ar(rec) == pytest.approx(0.5 * (0.8 + 0.6))
    assert pair_ar({"errors": None, "diameter": 0.1, "image_width": 640}) == 0.0


def test_paired_bootstrap_finds_a_constant_improvement_and_no_difference():
    a = np.random.default_rng(0).uniform(size=50)
    out = paired_bootstrap(a, a + 0.1)
    assert out["diff"] == pytest.approx(0.1) and out["lo"] == pytest.approx(0.1) and out["p_b_better"] == 1.0
    same = paired_bootstrap(a, a)
    assert same["lo"] == same["hi"] == 0.0


def test_paired_records_match_by_pair_and_keep_a_rotation_range(monkeypatch):
    import regtool.eval.bench as bench
    from regtool.eval.compare import paired_records

    def rec(pair_id, rot, mssd):
        return {"pair_id": pair_id, "method": "cvsi", "rotation_deg": rot, "diameter": 0.1, "image_width": 640,
                "errors": {"mssd": mssd, "mspd": 1.0}}

    runs = {"a": [rec("p0", 10.0, 0.001), rec("p1", 70.0, 0.001), rec("p2", 180.0, 0.001)],
            "b": [rec("p2", 180.0, 1.0), rec("p1", 70.0, 1.0), rec("p0", 10.0, 1.0), rec("p9", 5.0, 1.0)]}
    monkeypatch.setattr(bench, "load_records", lambda out: (runs[out], []))
    a, b = paired_records("a", "b", "cvsi", "cvsi")
    assert a.tolist() == [1.0, 1.0, 1.0] and b.tolist() == [0.5, 0.5, 0.5]       # p9 has no partner
    assert len(paired_records("a", "b", "cvsi", "cvsi", (60.0, 90.0))[0]) == 1
    assert len(paired_records("a", "b", "cvsi", "cvsi", (120.0, 180.0))[0]) == 1   # 180 deg belongs to the last bin
    assert len(paired_records("a", "b", "cvsi", "cvsi", (20.0, 60.0))[0]) == 0
