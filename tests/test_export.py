"""`regnet export`: exported experts and the whole cascade give the checkpoint's / the Python cascade's
outputs, load with nothing but torch, and carry their metadata; the torch projection equals the fast one."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from regnet_pl import export as export_module
from regnet_pl.cascade import Cascade, Expert, Preprocessing
from regnet_pl.cli import main
from regnet_pl.data.datamodule import network_size, scale_intrinsics
from regnet_pl.data.rig import open_source
from regnet_pl.export import (
    CascadeProgram,
    export_cascade,
    export_expert,
    load_program,
    project_inverse_depth_torch,
)
from regnet_pl.geometry import check_rigid, params_to_se3
from regnet_pl.models.regnet import RegNet
from regnet_pl.projection import project_inverse_depth

REPO = Path(__file__).resolve().parents[1]
DRIVE = "2011_09_26/2011_09_26_drive_{:04d}_sync"
HAS_ONNX = all(importlib.util.find_spec(m) for m in ("onnx", "onnxscript"))
HAS_ORT = importlib.util.find_spec("onnxruntime") is not None



@pytest.fixture(scope="module")
def expert_ckpt(smoke_expert_ckpt) -> Path:
    return smoke_expert_ckpt


@pytest.fixture(scope="module")
def cascade_file(expert_ckpt, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("export_cascade") / "cascade.yaml"
    path.write_text(
        f"name: tiny\nexperts:\n  - {expert_ckpt}\n  - {{name: again, checkpoint: {expert_ckpt}}}\n"
    )
    return path


@pytest.fixture(scope="module")
def frames(tiny_synthetic_root, expert_ckpt):
    crop = Expert.from_checkpoint(expert_ckpt).preprocessing.crop
    source = open_source(tiny_synthetic_root / DRIVE.format(1), crop=crop)
    return [source[i] for i in range(2)]


LOAD_WITH_TORCH_ONLY = """
import importlib.abc, sys


class Refuse(importlib.abc.MetaPathFinder):  # deployment has torch only: make everything else unimportable
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('regnet_pl', 'lightning', 'pytorch_lightning', 'roma', 'torchmetrics'):
            raise ImportError(f'{name} is not available when deploying')


sys.meta_path.insert(0, Refuse())
import torch

files, inputs_path, out_path = sys.argv[1:-2], sys.argv[-2], sys.argv[-1]
inputs = torch.load(inputs_path)
load = {'.pt': torch.jit.load, '.pt2': lambda f: torch.export.load(f).module()}
outputs = {f: load[f[f.rindex('.'):]](f)(*inputs) for f in files}
torch.save(outputs, out_path)
"""


def _origin_in_view(T, K, scale, image_size, min_depth) -> bool:
    """Whether the LiDAR origin, where padded points lie, lands in the image at network size under T (LiDAR →
    camera): if not, a projection that ignored the valid mask would drop the padding anyway."""
    h, w = network_size(image_size, scale)
    x, y, z = (float(v) for v in T[:3, 3])
    if z < min_depth:
        return False
    u, v, _ = scale_intrinsics(np.asarray(K), scale, image_size) @ np.array([x / z, y / z, 1.0])
    return 0 <= math.floor(v + 0.5) < h and 0 <= math.floor(u + 0.5) < w


def _run_with_torch_only(files, inputs, tmp_path):
    torch.save(inputs, tmp_path / "inputs.pt")
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            LOAD_WITH_TORCH_ONLY,
            *map(str, files),
            str(tmp_path / "inputs.pt"),
            str(tmp_path / "outputs.pt"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return torch.load(tmp_path / "outputs.pt")


def test_exported_expert_gives_the_checkpoints_outputs_with_torch_only(expert_ckpt, tmp_path, capsys):
    out = tmp_path / "exported"
    assert (
        main(
            [
                "export",
                "--checkpoint",
                str(expert_ckpt),
                "--format",
                "torchscript",
                "export",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    # torch's DeprecationWarning for torch.jit is hidden from a command's user: the command says it
    assert "note: torch deprecates TorchScript" in capsys.readouterr().err
    model = RegNet.load_expert(expert_ckpt)
    h, w = model.hparams.input_size
    files = [out / "20deg_1.5m.pt", out / "20deg_1.5m.pt2"]
    g = torch.Generator().manual_seed(3)
    image = torch.rand(5, 3, h, w, generator=g)  # a batch size the programs were not traced with
    depth = torch.rand(5, 1, h, w, generator=g) * (torch.rand(5, 1, h, w, generator=g) < 0.1)
    outputs = _run_with_torch_only(files, (image, depth), tmp_path)
    with torch.no_grad():
        raw, phi = model(image, depth), model.predict_phi(image, depth)
    for f in files:
        got_raw, got_phi = outputs[str(f)]
        assert got_phi.dtype == torch.float64 and got_phi.shape == (5, 4, 4)
        torch.testing.assert_close(got_raw, raw, atol=1e-5, rtol=0)
        torch.testing.assert_close(got_phi, phi, atol=1e-5, rtol=0)
        meta = json.loads(f.with_name(f.name + ".json").read_text())
        assert meta["kind"] == "expert" and meta["program"] == (
            "torchscript" if f.suffix == ".pt" else "export"
        )
        assert meta["representation"] == "dual_quaternion" and meta["f"] == 100.0
        assert (meta["max_rotation_deg"], meta["max_translation_m"]) == (20.0, 1.5)
        assert meta["input_size"] == [h, w]
        assert meta["preprocessing"]["scale"] == 0.2 and meta["preprocessing"]["crop"] == [370, 1224]
        assert meta["normalisation"]["rgb_mean"] == pytest.approx(model.rgb_mean.tolist())
        assert meta["verified_max_abs_diff"] <= 1e-5
        assert [i["name"] for i in meta["inputs"]] == ["image", "depth"]


def test_torch_projection_equals_the_fast_projection(frames):
    """The export's projection (torch only, no compaction) against regnet_pl.projection on a real frame.
    φ's x translation puts the LiDAR origin, where padded points lie, 1.1 m in front of the camera."""
    f = frames[0]
    phi = params_to_se3(torch.tensor([0.02, -0.01, 0.03, 1.4, -0.05, 0.2], dtype=torch.float64))
    T = (torch.from_numpy(f.T_cam_velo) @ phi)[None]
    points = torch.from_numpy(f.points)[None]
    valid = torch.ones(points.shape[:2], dtype=torch.bool)
    for scale in (1.0, 0.2):
        K = torch.from_numpy(scale_intrinsics(f.K, scale, f.image_size))[None]
        size = (round(f.image_size[0] * scale), round(f.image_size[1] * scale))
        ref = project_inverse_depth(points, K, T, size, min_depth=1.0)
        got = project_inverse_depth_torch(points, valid, K, T, size, 1.0)
        assert (ref > 0).sum() > 5000
        # the same point in every pixel: its inverse depth may differ in the last float32 bit, because the
        # two paths multiply different matrix shapes and the BLAS kernel's summation order depends on the
        # shape and the CPU (73 of 19877 pixels by 1 ulp on an AMD EPYC, none on the Xeon it was written on);
        # a pixel-boundary rounding that moves a point to another pixel (or out of the image) is rarer still
        moved = (got - ref).abs() > 1e-6 * ref
        assert moved.sum() <= 1e-4 * (ref > 0).sum(), moved.sum()
    # padding is ignored, by both projections; it is in view, so it would show if it were not
    assert _origin_in_view(T[0], f.K, scale, f.image_size, 1.0)
    padded = torch.cat([points, torch.zeros(1, 100, 4)], dim=1)
    mask = torch.cat([valid, torch.zeros(1, 100, dtype=torch.bool)], dim=1)
    assert not torch.equal(project_inverse_depth_torch(padded, torch.ones_like(mask), K, T, size, 1.0), got)
    torch.testing.assert_close(
        project_inverse_depth_torch(padded, mask, K, T, size, 1.0), got, atol=0, rtol=0
    )
    torch.testing.assert_close(
        project_inverse_depth(padded, K, T, size, min_depth=1.0, valid=mask), ref, atol=0, rtol=0
    )


def _cascade_inputs(cascade, frames, phi):
    prepared = cascade.prepare_frames(frames)
    scale = cascade.experts[0].preprocessing.scale
    K = torch.from_numpy(np.stack([f.K for f in frames]))
    T_init = torch.from_numpy(np.stack([f.T_cam_velo for f in frames])) @ phi
    valid = (
        prepared.valid
        if prepared.valid is not None
        else torch.ones(prepared.points.shape[:2], dtype=torch.bool)
    )
    return prepared, (prepared.images[scale], prepared.points, valid, K, T_init)


@pytest.mark.parametrize("fmt", ["torchscript", "export"])
def test_exported_cascade_gives_the_python_cascades_estimates(cascade_file, frames, tmp_path, fmt):
    cascade = Cascade.from_yaml(cascade_file)
    path = export_cascade(cascade, tmp_path, fmt)
    program = load_program(path, fmt)
    # x translations that put the LiDAR origin, where the padding lies, 1.1 m in front of the camera
    phi = params_to_se3(
        torch.tensor(
            [[0.05, -0.03, 0.02, 1.4, -0.2, 0.1], [-0.1, 0.02, 0.04, 1.35, 0.1, 0.2]], dtype=torch.float64
        )
    )
    prep = cascade.experts[0].preprocessing
    alone = []
    for idx in ([0], [1], [0, 1]):  # one frame each; two frames of different point counts (padded)
        prepared, inputs = _cascade_inputs(cascade, [frames[i] for i in idx], phi[idx])
        expected = cascade.run_prepared(prepared, inputs[-1]).T
        with torch.no_grad():
            got = program(*inputs)
        assert got.shape == expected.shape == (3, len(idx), 4, 4)
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
        with torch.no_grad():  # an N×3 cloud: the program was traced with N×4
            got3 = program(inputs[0], inputs[1][..., :3].contiguous(), *inputs[2:])
        torch.testing.assert_close(got3, expected, atol=1e-5, rtol=0)
        if len(idx) == 1:
            alone.append(got[:, 0])
    # padded, each frame gives what it gives alone (the padding is in view: ignoring valid would show)
    assert prepared.valid is not None and not bool(prepared.valid.all())
    for i, frame in enumerate(frames):
        if not bool(prepared.valid[i].all()):
            assert _origin_in_view(inputs[-1][i], frame.K, prep.scale, frame.image_size, prep.min_depth)
        torch.testing.assert_close(got[:, i], alone[i], atol=1e-5, rtol=0)
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    assert meta["kind"] == "cascade" and [s["stage"] for s in meta["stages"]] == [1, 2]
    assert [i["name"] for i in meta["inputs"]] == ["image", "points", "valid", "K", "T_init"]


def test_whole_cascade_needs_one_network_scale():
    experts = [
        Expert.from_model(
            RegNet(input_size=Preprocessing((96, 200), s, 3, 1.0).network_size((96, 200)), width=0.125),
            Preprocessing((64, 200), s, 3, 1.0),
        )
        for s in (0.5, 0.25)
    ]
    with pytest.raises(ValueError, match=r"network scales \[0.25, 0.5\].*export the experts one by one"):
        CascadeProgram(Cascade(experts))


def test_whole_cascade_needs_a_cascade_file(expert_ckpt, tmp_path, capsys):
    assert main(["export", "--checkpoint", str(expert_ckpt), "--whole-cascade", "--out", str(tmp_path)]) == 2
    assert "--whole-cascade needs --cascade" in capsys.readouterr().err


def test_checkpoints_that_share_an_expert_name_get_their_place_in_the_list(expert_ckpt, tmp_path, capsys,
                                                                           monkeypatch):
    """docs/calibrate.md: ``--checkpoint`` files are named ``<expert name>.<ext>``, and ``<expert name>_<k>`` (k from
    1, the checkpoint's place) for a name two of them share, so that neither program overwrites the other."""
    written = []

    def record(expert, out, name, fmt, device):
        written.append((name, fmt))
        return Path(out) / f"{name}.pt2"

    monkeypatch.setattr(export_module, "export_expert", record)
    assert main(["export", "--checkpoint", str(expert_ckpt), "--out", str(tmp_path / "one")]) == 0
    assert main(["export", "--checkpoint", str(expert_ckpt), str(expert_ckpt), "--out", str(tmp_path / "two")]) == 0
    assert written == [("20deg_1.5m", "export"), ("20deg_1.5m_1", "export"), ("20deg_1.5m_2", "export")]
    assert f"wrote {tmp_path / 'two' / '20deg_1.5m_2.pt2'}" in capsys.readouterr().out


def test_out_that_is_a_file_is_refused_before_exporting_regression(expert_ckpt, tmp_path, capsys):
    """--out read as a file name: FileExistsError from mkdir, as a traceback."""
    target = tmp_path / "model.pt"
    target.write_text("keep me")
    assert main(["export", "--checkpoint", str(expert_ckpt), "--out", str(target)]) == 2
    assert f"--out {target}: exists and is not a folder" in capsys.readouterr().err
    assert target.read_text() == "keep me"


def test_onnx_without_the_extra_says_what_to_install(expert_ckpt, tmp_path, capsys, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "onnxscript" else real(name, *a)
    )
    assert main(["export", "--checkpoint", str(expert_ckpt), "--format", "onnx", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--format onnx needs" in err and "onnxscript" in err and "pip install -e '.[onnx]'" in err
    assert not list(tmp_path.iterdir())


@pytest.mark.skipif(
    not (HAS_ONNX and HAS_ORT), reason="needs the onnx extra (onnx, onnxscript) and onnxruntime"
)
def test_onnx_expert_gives_the_checkpoints_outputs(expert_ckpt, tmp_path):
    assert main(["export", "--checkpoint", str(expert_ckpt), "--format", "onnx", "--out", str(tmp_path)]) == 0
    model = RegNet.load_expert(expert_ckpt)
    h, w = model.hparams.input_size
    image, depth = torch.rand(3, 3, h, w), torch.rand(3, 1, h, w) * 0.3
    raw, phi = load_program(tmp_path / "20deg_1.5m.onnx", "onnx")(image, depth)
    with torch.no_grad():
        torch.testing.assert_close(raw, model(image, depth), atol=1e-5, rtol=0)
        torch.testing.assert_close(phi, model.predict_phi(image, depth), atol=1e-5, rtol=0)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["export", "onnx"])
def test_whole_cascade_as_torch_export_and_onnx(cascade_file, frames, tmp_path, fmt):
    if fmt == "onnx" and not (HAS_ONNX and HAS_ORT):
        pytest.skip("needs the onnx extra (onnx, onnxscript) and onnxruntime")
    cascade = Cascade.from_yaml(cascade_file)
    program = load_program(export_cascade(cascade, tmp_path, fmt), fmt)
    phi = params_to_se3(torch.tensor([[0.05, -0.03, 0.02, 0.3, -0.2, 0.1]] * 2, dtype=torch.float64))
    prepared, inputs = _cascade_inputs(cascade, frames, phi)
    expected = cascade.run_prepared(prepared, inputs[-1]).T
    for points in (inputs[1], inputs[1][..., :3].contiguous()):  # N×4 as traced, and N×3
        with torch.no_grad():
            got = program(inputs[0], points, *inputs[2:])
        torch.testing.assert_close(got[0] if isinstance(got, tuple) else got, expected, atol=1e-5, rtol=0)
    if fmt == "export":  # regression: an int mask failed inside ("bitwise_and_cpu" ...), naming no input
        with torch.no_grad(), pytest.raises(Exception, match="dtype mismatch"):
            program(inputs[0], inputs[1], inputs[2].long(), *inputs[3:])


def test_batch_norm_expert_trained_by_regnet_fit_exports_to_torchscript_and_onnx(tiny_synthetic_root, tmp_path):
    """`--model.norm batch` end to end: regnet fit, then every export format gives the checkpoint's outputs
    (eval-mode BatchNorm: the running statistics, whatever the batch)."""
    from regnet_pl.training import run_lightning_cli

    ckpt_dir = tmp_path / "ckpt"
    run_lightning_cli(["fit", "--config", str(REPO / "conf" / "smoke.yaml"), f"--data.root={tiny_synthetic_root}",
                       f"--checkpoint.dirpath={ckpt_dir}", "--trainer.logger=false", "--model.norm=batch"])
    ckpt = ckpt_dir / "last.ckpt"
    model = RegNet.load_expert(ckpt)
    assert model.hparams.norm == "batch"
    formats = ["torchscript", "export"] + (["onnx"] if HAS_ONNX and HAS_ORT else [])
    assert main(["export", "--checkpoint", str(ckpt), "--format", *formats, "--out", str(tmp_path / "out")]) == 0
    h, w = model.hparams.input_size
    g = torch.Generator().manual_seed(4)
    image = torch.rand(3, 3, h, w, generator=g)
    depth = torch.rand(3, 1, h, w, generator=g) * (torch.rand(3, 1, h, w, generator=g) < 0.1)
    with torch.no_grad():
        raw = model(image, depth)
    for fmt, suffix in (("torchscript", ".pt"), ("export", ".pt2"), ("onnx", ".onnx")):
        if fmt in formats:
            got_raw, _ = load_program(tmp_path / "out" / f"20deg_1.5m{suffix}", fmt)(image, depth)
            torch.testing.assert_close(got_raw, raw, atol=1e-5, rtol=0, msg=fmt)


@pytest.mark.parametrize("representation", ["euler", "euler_range", "quaternion", "dual_quaternion"])
def test_every_representation_exports_with_torch_export_regression(representation, tmp_path):
    """roma split Euler angles by len(), which under torch.export is the batch: a bare AssertionError."""
    prep = Preprocessing((96, 200), 0.5, 3, 1.0)
    model = RegNet(representation=representation, input_size=prep.network_size((96, 200)), width=0.125).eval()
    with torch.no_grad():
        model.network.fc2.weight.mul_(5)  # a φ̂ away from the identity
    path = export_expert(Expert.from_model(model, prep), tmp_path, "e", "export")
    image, depth = torch.rand(3, 3, 48, 100), torch.rand(3, 1, 48, 100) * 0.3
    with torch.no_grad():
        _, phi = load_program(path, "export")(image, depth)
        expected = model.predict_phi(image, depth)
    assert (expected - torch.eye(4, dtype=expected.dtype)).abs().max() > 1e-3
    torch.testing.assert_close(phi, expected, atol=1e-6, rtol=0)
    assert json.loads(path.with_name(path.name + ".json").read_text())["verified_max_abs_diff"] <= 1e-6


def test_a_program_that_fails_its_check_is_not_left_under_its_name_regression(tmp_path, monkeypatch):
    """The program was renamed into place before its check, so a failed check left the unchecked program
    beside the .json of the earlier export, which described another file."""
    prep = Preprocessing((96, 200), 0.5, 3, 1.0)
    earlier = Expert.from_model(RegNet(input_size=prep.network_size((96, 200)), width=0.125).eval(), prep)
    path = export_expert(earlier, tmp_path, "e", "torchscript")
    before = path.read_bytes()
    monkeypatch.setattr(export_module, "VERIFY_ATOL", -1.0)
    other = Expert.from_model(RegNet(input_size=prep.network_size((96, 200)), width=0.125).eval(), prep)
    with pytest.raises(RuntimeError, match="differs from the model.*not written"):
        export_expert(other, tmp_path, "e", "torchscript")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.pt", "e.pt.json"]
    assert path.read_bytes() == before
    meta = json.loads(path.with_name("e.pt.json").read_text())
    assert meta["sha256"] == hashlib.sha256(before).hexdigest()
    # regression: the metadata named the torch version only, not what exported it (regnet-pl, its commit)
    from regnet_pl.tracking import provenance

    assert meta["provenance"] == provenance()


def test_export_prints_nothing_of_the_exporters_own_regression(tmp_path, caplog):
    """`regnet export` printed the tracer's notes on shape checks, torch's LeafSpec deprecation and, for ONNX,
    the list of torchvision ops the exporter skips: dozens of lines around the two the user asked for."""
    prep = Preprocessing((96, 200), 0.5, 3, 1.0)
    expert = Expert.from_model(RegNet(input_size=prep.network_size((96, 200)), width=0.125).eval(), prep)
    formats = ["torchscript", "export", *(["onnx"] if HAS_ONNX else [])]
    with warnings.catch_warnings(record=True) as caught, caplog.at_level(logging.WARNING):
        warnings.simplefilter("always")
        for fmt in formats:
            export_expert(expert, tmp_path, "e", fmt)
    # what Python shows by default: not the DeprecationWarnings of torch's own modules
    shown = [w for w in caught if not issubclass(w.category, DeprecationWarning | PendingDeprecationWarning)]
    assert [f"{w.category.__name__}: {str(w.message)[:120]}" for w in shown] == []
    assert [r.getMessage()[:120] for r in caplog.records] == []


def test_the_default_format_is_torch_export_not_the_deprecated_torchscript(expert_ckpt, tmp_path, capsys):
    assert main(["export", "--checkpoint", str(expert_ckpt), "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["20deg_1.5m.pt2", "20deg_1.5m.pt2.json"]
    assert "TorchScript" not in capsys.readouterr().err


def _tiny_expert() -> Expert:
    prep = Preprocessing((96, 200), 0.5, 3, 1.0)
    return Expert.from_model(RegNet(input_size=prep.network_size((96, 200)), width=0.125).eval(), prep)


@pytest.mark.parametrize("fmt", ["torchscript", "export"])
def test_a_program_refuses_a_uint8_image_and_a_wrong_image_size_regression(tmp_path, fmt):
    """torch.jit.trace drops Python checks: a .pt expert ran on a 90×300 image, and a .pt or .pt2 one on a uint8
    0-255 image (the raw output off by 36.7), each giving a meaningless estimate without an error."""
    expert = _tiny_expert()
    program = load_program(export_expert(expert, tmp_path, "e", fmt), fmt)
    image, depth = export_module.expert_inputs(expert.input_size, 2)
    with torch.no_grad():
        program(image, depth)
        with pytest.raises(Exception, match="float32|dtype mismatch"):
            program((image * 255).to(torch.uint8), depth)
        h, w = expert.input_size
        with pytest.raises(Exception, match=rf"image must be B×3×{h}×{w}|Guard failed"):
            program(image[..., :-2], depth[..., :-2])


def test_a_torchscript_cascade_checks_its_inputs_regression(cascade_file, tmp_path):
    """A traced cascade ran on another image size and said "expected scalar type Double" for float64 points, the
    reverse of what was passed, or gave the bare TorchScript interpreter error."""
    cascade = Cascade.from_yaml(cascade_file)
    program = load_program(export_cascade(cascade, tmp_path, "torchscript"), "torchscript")
    image, points, valid, K, T = export_module.cascade_inputs(CascadeProgram(cascade), 2)
    with torch.no_grad():
        assert program(image, points, valid, K, T).shape == (3, 2, 4, 4)
        for bad, message in [((image[..., :-2], points, valid, K, T), "image must be B×3×"),
                             ((image, points.double(), valid, K, T), "points must be float32"),
                             ((image, points[:1], valid[:1], K, T), "points must be B×N×3 or B×N×4 with B = 2"),
                             ((image, points, valid[:, :-1], K, T), "valid must be a bool B×N mask"),
                             ((image, points, valid, K[:1], T), "K must be B×3×3"),
                             # regression: a float32 K ran, though the .json and the other formats say float64
                             ((image, points, valid, K.float(), T), "K and T_init must be float64")]:
            with pytest.raises(Exception, match=message):
                program(*bad)


def test_a_cascade_is_checked_stage_by_stage_not_end_to_end_regression(cascade_file):
    """`--whole-cascade --format onnx` of five experts failed: onnxruntime's float32 convolutions moved T by 2e-6
    after stage 1, two points crossed a pixel boundary at stage 2, and the chained estimates parted by 5e-4, over
    the 1e-4 the check allowed. Each stage is now checked from the written program's own estimate before it."""
    program = CascadeProgram(Cascade.from_yaml(cascade_file))
    inputs = export_module.cascade_inputs(program, 2, 3000, seed=1)
    points, K = program.network_inputs(inputs[1], inputs[3])
    with torch.no_grad():
        T = [inputs[4]]
        T.append(program.step(0, inputs[0], points, inputs[2], K, T[0]) + 2e-6)  # another runtime's rounding
        T.append(program.step(1, inputs[0], points, inputs[2], K, T[1]))
        assert export_module._stage_diff(program, inputs, torch.stack(T)) == pytest.approx(2e-6, rel=1e-3)
        T[2] = T[2] + 1e-3  # a stage that computes something else
        assert export_module._stage_diff(program, inputs, torch.stack(T)) > 9e-4


def test_a_failed_check_is_one_line_and_exit_1_and_formats_add_up_regression(expert_ckpt, tmp_path, capsys,
                                                                          monkeypatch):
    """A failed check ended in a 30-line traceback; `--format export --format torchscript` wrote only the .pt."""
    assert main(["export", "--checkpoint", str(expert_ckpt), "--out", str(tmp_path / "a"), "--format", "export",
                 "--format", "torchscript", "export"]) == 0
    assert sorted(p.suffix for p in (tmp_path / "a").iterdir()) == [".json", ".json", ".pt", ".pt2"]
    monkeypatch.setattr(export_module, "VERIFY_ATOL", -1.0)
    capsys.readouterr()
    assert main(["export", "--checkpoint", str(expert_ckpt), "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("regnet export: error: ") and "differs from the model" in err and err.count("\n") == 1
    assert not any((tmp_path / "b").glob("*.pt2"))


def test_a_folder_without_room_is_refused_before_torch_aborts_regression(tmp_path, monkeypatch):
    """torch.jit.save on a full disk aborted the process (SIGABRT, a C++ frame dump) and left its temporary file."""
    import shutil

    expert = _tiny_expert()
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(export_module.shutil, "disk_usage", lambda p: usage._replace(free=100_000))
    with pytest.raises(ValueError, match=r"MiB free, too little for e.pt \(about .* MiB\)"):
        export_expert(expert, tmp_path, "e", "torchscript")
    assert list(tmp_path.iterdir()) == []


def test_a_cascade_program_that_outputs_nan_fails_its_check_regression(cascade_file):
    """Python's max() drops a NaN after a number: a program whose later stages gave NaN passed the stage check with
    verified_max_abs_diff 0.0."""
    program = CascadeProgram(Cascade.from_yaml(cascade_file))
    inputs = export_module.cascade_inputs(program, 2, 3000, seed=1)
    with torch.no_grad():
        T = program(*inputs).clone()
    T[1:] = torch.nan
    assert math.isnan(export_module._stage_diff(program, inputs, T))
    nan = torch.full((2,), math.nan)
    assert math.isnan(export_module._max_diff((torch.zeros(2), torch.zeros(2)), (torch.zeros(2), nan)))


@pytest.mark.parametrize("fmt", ["torchscript", "export"])
def test_an_exported_program_given_as_a_checkpoint_is_named_as_such_regression(tmp_path, fmt):
    """A .pt2 given as --checkpoint read "... your checkpoint file is corrupted", a .pt torch's advice to load it
    with weights_only=False (which runs code from the file)."""
    path = export_expert(_tiny_expert(), tmp_path, "e", fmt)
    kind = {"torchscript": "TorchScript", "export": "torch.export"}[fmt]
    with pytest.raises(ValueError, match=rf"e\.pt2?: a {kind} program \(regnet export\), not a training checkpoint"):
        Expert.from_checkpoint(path)


def test_the_json_names_the_device_the_undistortion_and_the_crop_window_regression(tmp_path):
    """A program's .json did not say which device its inputs must be on (a program runs on the one it was exported
    on), that the image must be undistorted, nor where the crop lies and how K follows it: the uncropped image's K
    moved a tiny cascade's estimate by 1.2 cm on a KITTI frame, without an error."""
    from regnet_pl.data.crop import CropWindow

    expert = _tiny_expert()
    cascade_meta = json.loads(Path(f"{export_cascade(Cascade([expert, expert]), tmp_path, 'export')}.json").read_text())
    expert_meta = json.loads(Path(f"{export_expert(expert, tmp_path, 'e', 'export')}.json").read_text())
    assert cascade_meta["device"] == expert_meta["device"] == "cpu"
    units = {i["name"]: i["unit"] for i in cascade_meta["inputs"]}
    assert "undistorted" in units["image"] and "undistorted" in units["K"]
    assert "rows IH - ch to IH - 1" in units["image"] and "left = floor((IW - cw) / 2)" in units["image"]
    assert "cx - left and cy - (IH - ch)" in units["K"]
    assert "undistorted" in expert_meta["preprocessing"]["image"]
    window = CropWindow.fit((375, 1241), (370, 1224), "test")  # what the statement says: 5 and floor(8.5) = 8
    assert (window.top, window.left) == (375 - 370, (1241 - 1224) // 2)


def test_a_sigterm_while_a_program_is_written_leaves_no_temporary_file_regression(expert_ckpt, tmp_path,
                                                                                   monkeypatch):
    """`timeout` / `systemctl stop` during the writing left a hidden .<name>.tmp-<pid>.pt2 in --out (Python's
    default SIGTERM ends the process without the clean-up a Ctrl-C gets)."""
    import signal

    out = tmp_path / "out"
    real = export_module._verify

    def stopped(*args, **kwargs):
        diff = real(*args, **kwargs)  # the temporary file is written and loaded back
        assert any(out.glob(".*.tmp-*"))
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # would end pytest itself, the file left behind
            pytest.fail("a SIGTERM now ends the process at once and leaves the temporary file")
        signal.raise_signal(signal.SIGTERM)
        return diff

    monkeypatch.setattr(export_module, "_verify", stopped)
    with pytest.raises(SystemExit) as stop:
        main(["export", "--checkpoint", str(expert_ckpt), "--out", str(out)])
    assert stop.value.code == 143
    assert list(out.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


FORMATS_ONNX_SLOW = ["torchscript", "export", pytest.param("onnx", marks=pytest.mark.slow)]


def _skip_without_onnx(fmt):
    if fmt == "onnx" and not (HAS_ONNX and HAS_ORT):
        pytest.skip("needs the onnx extra (onnx, onnxscript) and onnxruntime")


@pytest.mark.parametrize("fmt", FORMATS_ONNX_SLOW)
def test_an_expert_program_answers_nan_for_an_empty_depth_image_regression(tmp_path, fmt):
    """An all-zero depth image (no LiDAR point in view) gave a plausible φ̂ (0.38 m on a KITTI frame) in every
    format; the program cannot raise on values, so that frame's φ̂ is NaN, and the other frame's is the model's."""
    _skip_without_onnx(fmt)
    expert = _tiny_expert()
    program = load_program(export_expert(expert, tmp_path, "e", fmt), fmt)
    image, depth = export_module.expert_inputs(expert.input_size, 2)
    depth[1] = 0
    with torch.no_grad():
        raw, phi = program(image, depth)
        expected = expert.model.predict_phi(image[:1], depth[:1])
    assert bool(torch.isnan(phi[1]).all())
    torch.testing.assert_close(phi[:1], expected, atol=1e-5, rtol=0)
    assert bool(torch.isfinite(raw).all())


@pytest.mark.parametrize("fmt", FORMATS_ONNX_SLOW)
def test_a_cascade_program_answers_nan_for_a_bad_t_init_or_no_point_in_view_regression(cascade_file, frames,
                                                                                       tmp_path, fmt):
    """A NaN T_init gave NaN in some entries of T and numbers in others; a non-rigid or reflected T_init, one in mm
    (no point in view) or a frame of padding only gave a plausible T in every format, where Cascade.run refuses or
    warns. Such a frame's T[1:] is now NaN, the others of the batch are unaffected, T[0] is T_init still."""
    _skip_without_onnx(fmt)
    cascade = Cascade.from_yaml(cascade_file)
    program = load_program(export_cascade(cascade, tmp_path, fmt), fmt)
    base = torch.from_numpy(frames[0].T_cam_velo) @ params_to_se3(
        torch.tensor([0.05, -0.03, 0.02, 0.3, -0.2, 0.1], dtype=torch.float64))
    rounded = base.numpy().round(4)  # a calib.yaml rotation to 4 decimals: Cascade.run accepts it
    good = torch.stack([base, torch.from_numpy(rounded)])
    nan_t, inf_t, scaled, reflected, bottom, mm = (base.clone() for _ in range(6))
    nan_t[0, 3] = math.nan
    inf_t[1, 3] = math.inf
    scaled[:3, :3] *= 1.01
    reflected[:3, 0] *= -1
    bottom[3, 2] = 1e-3
    mm[:3, 3] *= 1000
    bad = torch.stack([nan_t, inf_t, scaled, reflected, bottom, mm, base])
    n = len(good) + len(bad)
    _, inputs = _cascade_inputs(cascade, [frames[0]] * n, torch.eye(4, dtype=torch.float64))
    image, points, valid, K, _ = inputs
    valid = valid.clone()
    valid[-1] = False  # a frame of padding only
    T_init = torch.cat([good, bad])
    with torch.no_grad():
        got = program(image, points, valid, K, T_init)
    got = got[0] if isinstance(got, tuple) else got
    expected = cascade.run_prepared(cascade.prepare_frames([frames[0]] * len(good)), good).T
    torch.testing.assert_close(got[:, : len(good)], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(got[0], T_init, atol=0, rtol=0, equal_nan=True)
    for i in range(len(good), n):
        assert bool(torch.isnan(got[1:, i]).all()), i
    for T in bad[:5]:  # what Cascade.run refuses
        with pytest.raises(ValueError, match="T_init"):
            check_rigid(T[None], "T_init", atol=1e-4)
    with pytest.warns(UserWarning, match="fewer than"):  # and what it warns of
        cascade.run_frames(frames[:1], mm[None])


def test_the_traced_checks_refuse_larger_inputs_and_every_wrong_dtype(cascade_file, tmp_path):
    """What torch.jit.trace would drop without the scripted checks, each input on its own: a size larger than the
    program's (an RGBA image, 2 rows or columns more, 5 point columns, more clouds than images), a mask or T_init
    of another dtype or shape, each named in the error."""
    expert = _tiny_expert()
    program = load_program(export_expert(expert, tmp_path, "e", "torchscript"), "torchscript")
    image, depth = export_module.expert_inputs(expert.input_size, 2)
    bigger = torch.nn.functional.pad
    with torch.no_grad():
        for bad, message in [((torch.cat([image, image[:, :1]], 1), depth), "image must be B×3×"),
                             ((bigger(image, (0, 0, 0, 2)), bigger(depth, (0, 0, 0, 2))), "image must be B×3×"),
                             ((bigger(image, (0, 2)), bigger(depth, (0, 2))), "image must be B×3×"),
                             ((image, torch.cat([depth, depth], 1)), "depth must be B×1×"),
                             ((image, bigger(depth, (0, 2))), "depth must be B×1×"),
                             ((image, depth.double()), "depth must be float32")]:
            with pytest.raises(Exception, match=message):
                program(*bad)
    cascade = Cascade.from_yaml(cascade_file)
    program = load_program(export_cascade(cascade, tmp_path, "torchscript"), "torchscript")
    image, points, valid, K, T = export_module.cascade_inputs(CascadeProgram(cascade), 2)
    with torch.no_grad():
        for bad, message in [((image, torch.cat([points, points[..., :1]], -1), valid, K, T), "points must be B×N×3"),
                             ((image, points[..., :2].contiguous(), valid, K, T), "points must be B×N×3"),
                             ((image, torch.cat([points, points]), torch.cat([valid, valid]), K, T), "with B = 2"),
                             ((image, points, valid.to(torch.uint8), K, T), "valid must be a bool"),
                             ((image, points, valid, K, T[:, :3]), "T_init B×4×4"),
                             ((image, points, valid, K, T.float()), "K and T_init must be float64")]:
            with pytest.raises(Exception, match=message):
                program(*bad)


def test_a_torch_export_program_refuses_every_wrong_dtype(cascade_file, tmp_path):
    """torch.export keeps shape guards but no dtype check: each input of another dtype is refused by the
    program's aten._assert_tensor_metadata, not run."""
    expert = _tiny_expert()
    program = load_program(export_expert(expert, tmp_path, "e", "export"), "export")
    image, depth = export_module.expert_inputs(expert.input_size, 2)
    cascade = Cascade.from_yaml(cascade_file)
    whole = load_program(export_cascade(cascade, tmp_path, "export"), "export")
    inputs = export_module.cascade_inputs(CascadeProgram(cascade), 2)
    with torch.no_grad():
        for bad in [(image.double(), depth), (image, depth.double())]:
            with pytest.raises(Exception, match="dtype mismatch"):
                program(*bad)
        for i, dtype in [(0, torch.float64), (1, torch.float64), (2, torch.uint8)]:
            bad = list(inputs)
            bad[i] = bad[i].to(dtype)
            with pytest.raises(Exception, match="dtype mismatch"):
                whole(*bad)


def test_the_programs_rigidity_test_is_cascade_runs_at_its_tolerance():
    """The in-graph test of T_init (export._rigid) accepts and refuses what Cascade.run's check_rigid(atol=1e-4) does,
    on either side of each bound: R·Rᵀ = I to 1e-3, the last row to 1e-4, det > 0, finite."""
    base = params_to_se3(torch.tensor([0.3, -0.2, 0.1, 1.0, -2.0, 0.5], dtype=torch.float64))
    cases = []
    for s in (1 + 4e-4, 1 + 6e-4, 1 - 4e-4, 1 - 6e-4):  # R·Rᵀ's diagonal off by about 2(s - 1)
        T = base.clone()
        T[:3, :3] *= s
        cases.append(T)
    for i, e in [(0, 9e-5), (2, 1.2e-4), (3, -9e-5), (3, 1.2e-4)]:
        T = base.clone()
        T[3, i] += e
        cases.append(T)
    for i, j, v in [(0, 3, 1e6), (0, 3, math.nan), (1, 3, math.inf), (2, 2, -math.inf), (0, 1, math.nan)]:
        T = base.clone()
        T[i, j] = v
        cases.append(T)
    reflected = base.clone()
    reflected[:3, 2] *= -1
    cases += [base, reflected]
    expected = []
    for T in cases:
        try:
            check_rigid(T[None], "T_init", atol=1e-4)
            expected.append(True)
        except ValueError:
            expected.append(False)
    assert expected == [True, False, True, False, True, False, True, False, True, False, False, False, False, True,
                        False]
    assert export_module._rigid(torch.stack(cases)).tolist() == expected


def test_torch_projection_drops_points_nearer_than_min_depth_as_the_fast_one():
    """Points in view nearer than min_depth (and one at the camera centre, Z = 0) are dropped, one at exactly
    min_depth is kept, as regnet_pl.projection does: a real scan has none in front of the camera to show it."""
    K = torch.tensor([[[50.0, 0, 39.5], [0, 50.0, 19.5], [0, 0, 1]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None]
    z = torch.tensor([0.0, 0.5, 0.99, 1.0, 2.0, 3.0])
    xy = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [-0.1, 0.05], [0.3, -0.2], [0.0, 0.0]])
    points = torch.cat([xy * z.clamp(min=1)[:, None], z[:, None]], dim=1)[None].float()
    valid = torch.ones(1, len(z), dtype=torch.bool)
    got = project_inverse_depth_torch(points, valid, K, T, (40, 80), 1.0)
    ref = project_inverse_depth(points, K, T, (40, 80), min_depth=1.0)
    torch.testing.assert_close(got, ref, atol=0, rtol=0)
    assert sorted(got[got > 0].tolist()) == pytest.approx([1 / 3, 0.5, 1.0])


def test_a_whole_cascade_needs_a_crop():
    expert = Expert.from_model(RegNet(input_size=(48, 100), width=0.125).eval(), Preprocessing(None, 0.5, 3, 1.0))
    with pytest.raises(ValueError, match="state no crop.*needs the crop"):
        CascadeProgram(Cascade([expert]))


def test_each_stage_of_a_cascade_program_uses_its_own_expert_kernel_and_min_depth():
    """Two different experts with different densify kernels and minimum depths: the program's stages give
    Cascade.run's estimates, stage by stage (the test cascade file repeats one expert and one preprocessing)."""
    torch.manual_seed(5)
    experts = []
    for kernel, min_depth in ((3, 1.0), (7, 6.0)):
        prep = Preprocessing((96, 200), 0.5, kernel, min_depth)
        model = RegNet(input_size=prep.network_size((96, 200)), width=0.125).eval()
        with torch.no_grad():
            model.network.fc2.weight.mul_(5)  # a φ̂ away from the identity
        experts.append(Expert.from_model(model, prep))
    cascade = Cascade(experts)
    program = CascadeProgram(cascade)
    _, points, valid, K, T_init = export_module.cascade_inputs(program, 1, 3000)
    image = np.random.default_rng(0).integers(0, 256, (96, 200, 3), dtype=np.uint8)
    expected = cascade.run([image], [points[0]], K[0], T_init[0], warn=False).T
    with torch.no_grad():
        got = program(Cascade._image_tensor([image], 0.5, (96, 200)), points, valid, K, T_init)
    assert (expected[2] - expected[1]).abs().max() > 1e-3
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)
