"""bench/summary.py renders every committed result in bench/results/ with its own formatter."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RESULTS = sorted(p for p in (REPO / "bench" / "results").glob("*.json") if not p.stem.endswith("_quick"))


@pytest.mark.parametrize("path", RESULTS, ids=[p.stem for p in RESULTS])
def test_each_committed_result_has_a_formatter_that_reads_it(load_bench, path):
    summary = load_bench("summary")
    kind = summary.kind(path.stem)
    assert kind in summary.FORMATS, f"{path.name}: no formatter in bench/summary.py (it would print raw keys)"
    rows = summary.FORMATS[kind](json.loads(path.read_text()))  # a KeyError here: the layout changed
    assert rows and all(isinstance(r, str) and r for r in rows)


def test_a_result_of_an_unknown_layout_is_named_not_raised(load_bench, tmp_path, monkeypatch, capsys):
    summary = load_bench("summary")
    monkeypatch.setattr(summary, "RESULTS", tmp_path)
    (tmp_path / "model.json").write_text(json.dumps({"configs": {"x": {}}, "machine": {"cpu_model": "c"}}))
    assert summary.main([]) == 0
    text = (tmp_path / "SUMMARY.md").read_text()
    assert "## model" in text and "unexpected layout" in text and "machine: c" in text


def test_help_does_not_rewrite_the_summary_regression(load_bench, tmp_path, monkeypatch, capsys):
    """bench/summary.py read no arguments: `--help` rewrote the committed SUMMARY.md."""
    summary = load_bench("summary")
    monkeypatch.setattr(summary, "RESULTS", tmp_path)
    (tmp_path / "SUMMARY.md").write_text("kept")
    with pytest.raises(SystemExit) as exit_:
        summary.main(["--help"])
    assert exit_.value.code == 0 and "SUMMARY.md" in capsys.readouterr().out
    assert (tmp_path / "SUMMARY.md").read_text() == "kept"


def test_a_kitti_sample_location_that_holds_none_stops_the_bench_regression(load_bench, tmp_path, monkeypatch):
    """A wrong $REGNET_KITTI_SAMPLE was passed over for ../shared/data without a word (found by a docs walkthrough)."""
    common = load_bench("common")
    monkeypatch.setenv("REGNET_KITTI_SAMPLE", str(tmp_path / "nope"))
    with pytest.raises(SystemExit, match=r"\$REGNET_KITTI_SAMPLE .*nope holds no KITTI raw sample"):
        common.kitti_sample_root()
    with pytest.raises(SystemExit, match=r"--root .*elsewhere holds no KITTI raw sample"):
        common.kitti_sample_root(str(tmp_path / "elsewhere"))


def test_a_quick_run_does_not_replace_the_measured_result_regression(load_bench, tmp_path, monkeypatch):
    """`bench_cascade.py --quick` (and bench_synthetic, bench_model, bench_gpu) wrote cascade.json itself: a smoke
    run replaced the measured numbers that the README quotes, and summary.py rendered 3 repeats as the result."""
    common = load_bench("common")
    monkeypatch.setattr(common, "RESULTS", tmp_path)
    assert common.write_result("cascade", {"x": 1}, quick=True) == tmp_path / "cascade_quick.json"
    assert common.write_result("cascade", {"x": 2}) == tmp_path / "cascade.json"
    assert common.write_result("gpu", {}, tmp_path / "own.json", quick=True) == tmp_path / "own.json"  # --out wins
    for script in sorted((REPO / "bench").glob("bench_*.py")):
        text = script.read_text()
        if '"--quick"' in text:
            calls = [line for line in text.splitlines() if "write_result(" in line]
            body = text[text.index(calls[0]):]
            assert calls and "quick=args.quick" in body[: body.index("\n\n")], script.name


def test_a_bench_result_records_the_version_commit_and_libraries_regression(load_bench, tmp_path):
    """A bench result named the commit (bench's own git call) but not whether the tree had uncommitted changes,
    nor lightning's, optuna's or mlflow's versions."""
    from regnet_pl.tracking import provenance

    common = load_bench("common")
    written = json.loads(common.write_result("cascade", {"x": 1}, tmp_path / "cascade.json").read_text())
    assert written == {"x": 1, "provenance": provenance()} and "lightning" in written["provenance"]["versions"]


def test_the_committed_summary_is_what_summary_py_writes_regression(load_bench, tmp_path, monkeypatch, capsys):
    """SUMMARY.md was written by an older summary.py (76 lines differed: one camera-dependence list where the README
    quotes the other), and a benchmark never run (gpu) was not listed although the docstring said so."""
    import shutil

    summary = load_bench("summary")
    for path in RESULTS:
        shutil.copy(path, tmp_path)
    monkeypatch.setattr(summary, "RESULTS", tmp_path)
    assert summary.main([]) == 0
    committed = (REPO / "bench" / "results" / "SUMMARY.md").read_text()
    assert (tmp_path / "SUMMARY.md").read_text() == committed, "run bench/summary.py and commit SUMMARY.md"
    assert set(summary.FORMATS) == set(summary.COMMANDS)
    (tmp_path / "gpu.json").unlink(missing_ok=True)
    summary.main([])
    assert "- gpu: no result; `make bench-gpu` on a CUDA device writes one" in (tmp_path / "SUMMARY.md").read_text()
