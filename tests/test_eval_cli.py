"""`regtool bench` command line: argument checks, merge-only mode, and a run on rendered pairs."""
import argparse
import json

import pytest

import regtool
from regtool.eval import bench, cli
from regtool.eval.bench import BenchSpec
from tests.test_eval_bench import make_pairs, write_box_mesh


def parse(argv):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(argv)


def test_unknown_method_is_an_input_error_naming_the_option(tmp_path):
    args = parse(["--data", "view-pairs", "--methods", "fpfh_ransac,no_such_method", "--out", str(tmp_path)])
    with pytest.raises(regtool.InputError, match="--methods"):
        cli.run(args)


def test_data_is_required_unless_merging(tmp_path):
    with pytest.raises(regtool.InputError, match="--data"):
        cli.run(parse(["--out", str(tmp_path)]))


@pytest.mark.parametrize("text,message", [
    ("{oops", "--options: not valid JSON"),
    ('{"test_centroid": 3}', '--options: expected {"method"'),
    ('{"ppf": {"voxel_rel": 0.04}}', "which --methods does not run"),
    ('{"test_centroid": {"no_such_option": 1}}', "unknown option"),      # before any pair runs
    ('{"test_centroid": {"preprocess": {"erosion_px": -1}}}', "erosion_px"),
    ('{"test_centroid": {"verifier": "no_such_verifier.json"}}', "verifier"),
])
def test_bad_options_are_an_input_error(tmp_path, text, message):
    args = parse(["--data", "x", "--methods", "test_centroid", "--options", text, "--out", str(tmp_path)])
    with pytest.raises(regtool.InputError, match=message):
        cli.run(args)


def test_options_reach_the_spec_as_given(tmp_path):
    args = parse(["--data", "x", "--methods", "test_centroid,fpfh_ransac",
                  "--options", '{"fpfh_ransac": {"voxel_rel": 0.04}}', "--out", str(tmp_path)])
    assert cli._spec_from_args(args).options == {"fpfh_ransac": {"voxel_rel": 0.04}}
    assert cli._spec_from_args(parse(["--data", "x", "--out", str(tmp_path)])).options == {}


def test_merge_through_the_regtool_command_builds_the_report(tmp_path):
    from regtool.cli import main

    pairs = make_pairs(write_box_mesh(tmp_path / "box.ply"), n=2, marked=())
    spec = BenchSpec(methods=["test_centroid"])
    for k in (0, 1):
        bench.run_shard(pairs, spec, tmp_path / "out", shard=(k, 2), progress=False)
    assert not (tmp_path / "out" / "report.md").exists()
    assert main(["bench", "--merge", "--out", str(tmp_path / "out")]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["n_records"] == summary["n_expected"] == 2


def test_merge_of_an_empty_directory_says_what_is_missing(tmp_path):
    with pytest.raises(regtool.InputError, match="no shards"):
        cli.run(parse(["--merge", "--out", str(tmp_path)]))


@pytest.mark.slow
def test_bench_runs_real_methods_on_a_rendered_protocol(tmp_path):
    methods = ["fpfh_ransac", "ppf_icp"]
    args = parse(["--data", "challenging", "--methods", ",".join(methods), "--pairs", "3",
                  "--out", str(tmp_path), "--no-progress"])
    assert cli.run(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n_records"] == 3 * len(methods)
