"""``--device`` and ``--threads``: the commands that run torch on the CPU take both, and refuse bad values."""

from __future__ import annotations

import re

import pytest
import torch

from regnet_pl.cli import main
from regnet_pl.runtime import resolve_device, set_threads


@pytest.fixture
def keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_set_threads_sets_torch_threads_and_none_keeps_them(keep_threads):
    # 3 is not torch's default on a 1- or 2-core runner: a None that reset the count to the default (or 1) shows
    for threads in (3, 1):
        set_threads(threads)
        assert torch.get_num_threads() == threads
        set_threads(None)
        assert torch.get_num_threads() == threads


@pytest.mark.parametrize("command", ["evaluate", "calibrate", "monitor", "experts"])
def test_threads_below_one_is_refused_in_one_line(command, keep_threads, tmp_path, capsys):
    """evaluate, calibrate and monitor had no --threads: the baselines ran on torch's default thread count,
    several times slower on a machine busy with other work than the single-threaded times docs/baselines.md
    gives."""
    args = {"evaluate": ["--cascade", "c.yaml", "--data", "d", "--perturbations", "p.csv", "--no-mlflow"],
            "calibrate": ["--cascade", "c.yaml", "--data", str(tmp_path)],
            "monitor": ["--cascade", "c.yaml", "--data", str(tmp_path)],
            "experts": []}[command]
    assert main([command, *args, "--threads", "0"]) == 2
    assert f"regnet {command}: error: --threads must be >= 1, got 0" in capsys.readouterr().err


def test_resolve_device_refuses_cuda_without_cuda():
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="--device no-such-device: not a torch device; expected cpu, cuda"):
        resolve_device("no-such-device")


@pytest.mark.parametrize("name, message", [
    # regressions: each was a traceback from inside the first forward (found by a README walkthrough)
    ("meta", "--device meta: regnet-pl cannot compute on 'meta'"),
    ("mps", "--device mps: mps is not available on this machine"),
    ("xpu", "--device xpu: xpu is not available on this machine"),
    ("gpu", "--device gpu: not a torch device; expected cpu, cuda, cuda:N (a GPU's index) or auto"),
])
def test_resolve_device_names_a_device_this_machine_lacks(name, message):
    backend = getattr(torch, name, None)
    if backend is not None and backend.is_available():
        pytest.skip(f"this machine has {name}")
    with pytest.raises(ValueError, match=re.escape(message)):
        resolve_device(name)


def test_resolve_device_names_a_gpu_index_beyond_the_count(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("cuda:0") == torch.device("cuda:0")
    with pytest.raises(ValueError, match=re.escape("--device cuda:1: this machine has 1 cuda device(s), indices 0..0")):
        resolve_device("cuda:1")
