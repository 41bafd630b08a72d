"""Shared fixtures: the real KITTI raw sample in ../shared/data, a deterministic torch, tiny synthetic drives
and a smoke expert, and the bench/ scripts as modules."""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


def _kitti_sample() -> Path | None:
    env = os.environ.get("REGNET_KITTI_SAMPLE")
    candidates = [Path(env)] if env else []
    candidates += [REPO_ROOT.parent / "shared" / "data" / "kitti_raw_sample", REPO_ROOT / "shared" / "data" /
                   "kitti_raw_sample"]
    for c in candidates:
        if (c / "2011_09_26" / "calib_cam_to_cam.txt").is_file():
            return c
    return None


@pytest.fixture(scope="session")
def kitti_sample_root() -> Path:
    """Root of the real KITTI raw sample (date 2011_09_26, drive 'unknown', 10 frames)."""
    root = _kitti_sample()
    if root is None:
        pytest.skip("real KITTI sample not found: set REGNET_KITTI_SAMPLE or provide ../shared/data/kitti_raw_sample")
    return root


@pytest.fixture
def kitti_sample_with_T(tmp_path, kitti_sample_root) -> Callable[[Callable[[np.ndarray], np.ndarray]], Path]:
    """A copy of the KITTI sample whose calib_velo_to_cam.txt holds ``change(T_cam0_velo)`` (4×4, metres);
    → the copy's drive folder."""

    def make(change: Callable[[np.ndarray], np.ndarray]) -> Path:
        shutil.copytree(kitti_sample_root, tmp_path / "raw", symlinks=True)
        calib = tmp_path / "raw" / "2011_09_26" / "calib_velo_to_cam.txt"
        fields = dict(line.split(": ", 1) for line in calib.read_text().splitlines())
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.array(fields["R"].split(), float).reshape(3, 3), np.array(fields["T"].split(), float)
        T = change(T)
        calib.write_text("".join(f"{k}: {' '.join(f'{v:.9e}' for v in values)}\n"
                                 for k, values in (("R", T[:3, :3].ravel()), ("T", T[:3, 3]))))
        return tmp_path / "raw" / "2011_09_26" / "2011_09_26_drive_unknown_sync"

    return make


@pytest.fixture(autouse=True)
def _seed_torch():
    torch.manual_seed(0)
    yield


@pytest.fixture
def terminal_sigint():
    """Python's own SIGINT handler, as a program started from a terminal has, for tests that send themselves a
    Ctrl-C: a job started in the background of a script ignores SIGINT, and regnet rightly keeps it ignored then.
    Whatever the test leaves (Lightning ignores further Ctrl-Cs after the first) is put back."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.fixture(scope="session")
def tiny_synthetic_root(tmp_path_factory) -> Path:
    """Two synthetic drives of three frames (KITTI raw layout), generated once per test session."""
    from regnet_pl.data.synthetic import generate

    root = tmp_path_factory.mktemp("synthetic")
    generate(root, drives=2, frames=3, seed=0, progress=False)
    return root


@pytest.fixture(scope="session")
def smoke_expert_ckpt(tmp_path_factory, tiny_synthetic_root) -> Path:
    """An expert trained for 4 steps with conf/smoke.yaml, once per session (no learning: plumbing only)."""
    from regnet_pl.training import run_lightning_cli

    ckpt_dir = tmp_path_factory.mktemp("smoke_expert")
    run_lightning_cli(["fit", "--config", str(REPO_ROOT / "conf" / "smoke.yaml"), f"--data.root={tiny_synthetic_root}",
                       f"--checkpoint.dirpath={ckpt_dir}", "--trainer.logger=false"])
    return ckpt_dir / "last.ckpt"


@pytest.fixture(scope="session")
def load_bench() -> Callable[[str], ModuleType]:
    """Import ``bench/<name>.py`` (which imports its neighbours, e.g. ``common``) as a module."""
    bench = REPO_ROOT / "bench"

    def load(name: str) -> ModuleType:
        sys.path.insert(0, str(bench))
        try:
            spec = importlib.util.spec_from_file_location(name, bench / f"{name}.py")
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            return module
        finally:
            sys.path.remove(str(bench))

    return load
