"""bench/bench_gpu.py (bench/gpu.sh) on the CPU: the script's logic, its JSON and its table; CUDA-only modes skip."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_cpu_smoke_run_writes_every_section_and_prints_the_table_last(tmp_path, capsys, load_bench):
    bench_gpu = load_bench("bench_gpu")
    out = tmp_path / "gpu.json"
    assert bench_gpu.main(["--device", "cpu", "--size", "cpu_small", "--quick", "--synthetic-frame",
                           "--modes", "fp32,tf32,channels_last,cuda_graphs", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    fwd = result["forward_batch1"]
    assert fwd["tf32"] == {"skipped": "tf32 needs a CUDA device"}
    assert fwd["cuda_graphs"] == {"skipped": "cuda_graphs needs a CUDA device"}
    assert fwd["fp32"]["median_ms"] > 0 and fwd["channels_last"]["runs"] == 5
    assert result["throughput"]["frames_per_s"] > 0
    # on the CPU the TF32 switch does nothing: the row says fp32 (it said tf32)
    assert "tf32" not in result["training"] and result["training"]["fp32"]["steps_per_s"] > 0
    assert result["cascade"]["mode"] == "fp32"
    assert result["cascade"]["frame"].endswith("2011_09_26_drive_0001_sync")  # the synthetic frame
    assert result["cascade"]["cascade"]["median_ms"] > result["cascade"]["five_forwards"]["median_ms"] * 0.5
    assert result["goals"]["best_forward_mode"] in ("fp32", "channels_last")
    printed = capsys.readouterr().out.rstrip().splitlines()
    assert printed[-1].startswith("cascade, 5 experts + re-projection")
    summary = load_bench("summary")
    assert "cuda_graphs skipped" in summary.gpu(result)[0]


@pytest.mark.parametrize(("argv", "message"), [
    (["--modes", "fp32,fp8"], "--modes: unknown fp8"),
])
def test_bad_arguments_are_one_line(argv, message, capsys, load_bench):
    with pytest.raises(SystemExit):
        load_bench("bench_gpu").main(["--device", "cpu", *argv])
    assert message in capsys.readouterr().err


def test_cuda_without_a_cuda_torch_says_so(load_bench):
    bench_gpu = load_bench("bench_gpu")
    if bench_gpu.torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit, match="sees no CUDA device"):
        bench_gpu.main(["--device", "cuda"])


def test_a_failing_mode_is_recorded_and_the_others_still_run(tmp_path, capsys, load_bench, monkeypatch):
    bench_gpu = load_bench("bench_gpu")
    real = bench_gpu.forward_callable

    def forward_callable(mode, *args):
        if mode == "compile":
            raise RuntimeError("Compiler: cc is not found\nlong backend traceback")
        return real(mode, *args)

    monkeypatch.setattr(bench_gpu, "forward_callable", forward_callable)
    out = tmp_path / "gpu.json"
    assert bench_gpu.main(["--device", "cpu", "--size", "cpu_small", "--quick", "--synthetic-frame",
                           "--modes", "fp32,compile", "--out", str(out)]) == 1
    fwd = json.loads(out.read_text())["forward_batch1"]
    assert fwd["compile"] == {"failed": "RuntimeError: Compiler: cc is not found"}
    assert fwd["fp32"]["median_ms"] > 0
    captured = capsys.readouterr()
    row = next(line for line in captured.out.splitlines() if line.startswith("forward compile"))
    assert row.split()[2:] == ["—", "FAILED:", "RuntimeError:", "Compiler:", "cc", "is", "not", "found"]
    assert "forward mode(s) failed: compile" in captured.err
    assert "compile failed" in load_bench("summary").gpu(json.loads(out.read_text()))[0]


def test_gpu_sh_names_the_missing_packages_before_loading_torch(tmp_path):
    # a Python without site-packages stands for an image whose CUDA torch lacks roma, pykitti, ...
    bare = tmp_path / "python"
    bare.write_text(f"#!/bin/sh\nexec {sys.executable} -S \"$@\"\n")
    bare.chmod(0o755)
    done = subprocess.run(["bash", str(REPO / "bench" / "gpu.sh")], env={**os.environ, "PYTHON": str(bare)},
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert "cannot import torch, lightning, torchmetrics, roma, pykitti" in done.stderr
    assert "Traceback" not in done.stderr
