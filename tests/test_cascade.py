"""The cascade: composition Ĥ ← Ĥ·φ̂⁻¹ in stage order, re-projection with the current estimate, per-expert
preprocessing, padded batches, and cascade files (paths, MLflow URIs, clear errors)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import regnet_pl.cascade as cascade_module
from regnet_pl.cascade import Cascade, CascadeError, Expert, Preprocessing
from regnet_pl.data.datamodule import CalibrationDataModule, network_size, scale_intrinsics
from regnet_pl.data.frame import Frame
from regnet_pl.geometry import params_to_se3, pose_error, se3_inverse, se3_to_params
from regnet_pl.models.regnet import RegNet
from regnet_pl.projection import densify, project_inverse_depth

REPO = Path(__file__).resolve().parents[1]
# the oracle tests' scans are a few hundred points (Cascade.run warns below MIN_POINTS_IN_VIEW in the image)
pytestmark = pytest.mark.filterwarnings("ignore:Cascade.run. frame")

H, W = 64, 200
K = np.array([[150.0, 0.0, 99.5], [0.0, 150.0, 31.5], [0.0, 0.0, 1.0]])
# camera looks along LiDAR +x (KITTI-like axes), slightly offset
T_GT = torch.tensor([[0.0, -1.0, 0.0, 0.05], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0, 0, 0, 1.0]],
                    dtype=torch.float64)
RANGES = [(20.0, 1.5), (10.0, 1.0), (5.0, 0.5), (2.0, 0.2), (1.0, 0.1)]
PHI = params_to_se3(torch.tensor([math.radians(15), math.radians(-12), math.radians(8), 1.2, -0.9, 0.5],
                                 dtype=torch.float64))


def _points(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = np.stack([rng.uniform(4, 40, n), rng.uniform(-15, 15, n), rng.uniform(-2, 3, n)], axis=1)
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], axis=1).astype(np.float32)


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8)


def _origin_pixel(T: torch.Tensor, K: np.ndarray, scale: float, image_size: tuple[int, int],
                  min_depth: float) -> tuple[float, int, int] | None:
    """Camera depth and (row, col) of the LiDAR origin — where ``Cascade.prepare`` puts its zero padding — at
    network size under ``T`` (LiDAR → camera), or None when it is not in view, i.e. dropped anyway."""
    size = network_size(image_size, scale)
    x, y, z = (float(v) for v in T[:3, 3])
    if z < min_depth:
        return None
    u, v, _ = scale_intrinsics(K, scale, image_size) @ np.array([x / z, y / z, 1.0])
    row, col = math.floor(v + 0.5), math.floor(u + 0.5)
    return (z, row, col) if 0 <= row < size[0] and 0 <= col < size[1] else None


class ProjectionSpy:
    """Wraps the cascade's projection and records the calibration every stage projected with."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[torch.Tensor] = []
        real = cascade_module.project_inverse_depth

        def spy(points, K, T, *args, **kwargs):
            self.calls.append(T.detach().clone().cpu())
            return real(points, K, T, *args, **kwargs)

        monkeypatch.setattr(cascade_module, "project_inverse_depth", spy)


class OracleExpert:
    """Knows H_gt: returns ``gain`` × the true decalibration of the projection it was given, each parameter
    clipped to its range — exact on its range when gain = 1. With ``depth_gain``, the x translation also gets
    ``depth_gain`` × the mean of the depth image it is given, so its estimate depends on that image."""

    def __init__(self, spy: ProjectionSpy, T_gt: torch.Tensor, rot_deg: float, trans_m: float, gain: float,
                 input_size: tuple[int, int], depth_gain: float = 0.0) -> None:
        self.spy, self.T_gt, self.gain, self.depth_gain = spy, T_gt, gain, depth_gain
        self.limit = torch.tensor([math.radians(rot_deg)] * 3 + [trans_m] * 3, dtype=torch.float64)
        self.hparams = {"max_rotation_deg": rot_deg, "max_translation_m": trans_m,
                        "representation": "dual_quaternion", "input_size": input_size}
        self.seen_shapes: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
        self.seen_depths: list[torch.Tensor] = []

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        self.seen_shapes.append((tuple(image.shape), tuple(depth.shape)))
        self.seen_depths.append(depth.detach().clone().cpu())
        T_current = self.spy.calls[-1]
        phi_true = se3_inverse(self.T_gt) @ T_current  # T_current = T_gt · φ_remaining
        params = torch.maximum(torch.minimum(se3_to_params(phi_true), self.limit), -self.limit)
        params = self.gain * params
        if self.depth_gain:
            params[:, 3] += self.depth_gain * depth.double().mean(dim=(1, 2, 3))
        return params_to_se3(params)


class InputSpy:
    """A :class:`~regnet_pl.cascade.PhiPredictor` that records the image and depth of every call; φ̂ from
    ``model`` when given, else the identity (the estimate stays T_init)."""

    def __init__(self, model: RegNet | None = None) -> None:
        self.model = model
        self.hparams = dict(model.hparams) if model is not None else {}
        self.images: list[torch.Tensor] = []
        self.depths: list[torch.Tensor] = []

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        self.images.append(image.detach().clone().cpu())
        self.depths.append(depth.detach().clone().cpu())
        if self.model is not None:
            return self.model.predict_phi(image, depth)
        return torch.eye(4, dtype=torch.float64).expand(image.shape[0], 4, 4)


def _oracle_cascade(spy, gain, ranges=RANGES, scale=0.5, depth_gain=0.0) -> tuple[Cascade, list[OracleExpert]]:
    prep = Preprocessing(crop=(H, W), scale=scale, densify_kernel=3, min_depth=1.0)
    size = prep.network_size((H, W))
    models = [OracleExpert(spy, T_GT, r, t, gain, size, depth_gain) for r, t in ranges]
    return Cascade([Expert.from_model(m, prep) for m in models]), models


def _run(cascade: Cascade, phi: torch.Tensor, batch: int = 1):
    T_init = (T_GT @ phi).expand(batch, 4, 4)
    return cascade.run([_image(i) for i in range(batch)], [_points(500 + 10 * i, i) for i in range(batch)], K,
                       T_init)


def test_exact_experts_recover_the_ground_truth(monkeypatch):
    spy = ProjectionSpy(monkeypatch)
    cascade, _ = _oracle_cascade(spy, gain=1.0)
    result = _run(cascade, PHI)
    assert result.T.shape == (6, 1, 4, 4) and result.phi.shape == (5, 1, 4, 4)
    torch.testing.assert_close(result.T[0, 0], T_GT @ PHI)
    # the first expert covers φ, so it alone lands on H_gt; the later ones then have nothing to correct
    torch.testing.assert_close(result.T[1, 0], T_GT, atol=1e-12, rtol=0)
    torch.testing.assert_close(result.final[0], T_GT, atol=1e-12, rtol=0)
    torch.testing.assert_close(result.decalibration()[-1, 0], PHI, atol=1e-12, rtol=0)


def test_stages_compose_in_order_and_strictly_improve(monkeypatch):
    """Experts that halve the error on their range (clipping beyond it): every stage must get better, the
    estimates must follow Ĥ_k = Ĥ_{k-1}·φ̂_k⁻¹, and stage k must project with Ĥ_{k-1}."""
    spy = ProjectionSpy(monkeypatch)
    cascade, models = _oracle_cascade(spy, gain=0.5)
    result = _run(cascade, PHI)
    errors = pose_error(result.T[:, 0], T_GT.expand(6, 4, 4))
    for key in ("angle_deg", "translation_m"):
        assert (errors[key][1:] < errors[key][:-1]).all(), (key, errors[key])
    # independent reference of the recursion, stage by stage
    T = T_GT @ PHI
    for k, model in enumerate(models):
        torch.testing.assert_close(spy.calls[k][0], T, atol=1e-12, rtol=0)  # re-projected with Ĥ_{k-1}
        params = se3_to_params(se3_inverse(T_GT) @ T).clamp(-model.limit, model.limit)
        T = T @ se3_inverse(params_to_se3(0.5 * params))
        torch.testing.assert_close(result.T[k + 1, 0], T, atol=1e-12, rtol=0)
    assert result.stage_names == ["20deg_1.5m", "10deg_1m", "5deg_0.5m", "2deg_0.2m", "1deg_0.1m"]
    assert len(result.seconds) == 5 and all(s >= 0 for s in result.seconds)


def test_batched_run_equals_one_frame_at_a_time(monkeypatch):
    """Frames with different point counts are padded; each frame's depth images and estimates must not depend
    on its batch. The padding (zero points at the LiDAR origin) must be in view, or a projection that ignored
    the valid mask would drop it anyway: φ puts the origin 1.1 m in front of the camera, inside the image."""
    spy = ProjectionSpy(monkeypatch)
    cascade, models = _oracle_cascade(spy, gain=0.5, depth_gain=1.0)  # φ̂ depends on the depth image
    phis = params_to_se3(torch.tensor([[0.1, -0.2, 0.05, 1.4, -0.3, 0.05], [-0.3, 0.1, 0.2, -1.0, 0.5, 0.1],
                                       [0.0, 0.0, 0.3, 1.35, 0.2, -0.1]], dtype=torch.float64))
    images = [_image(i) for i in range(3)]
    points = [_points(n, i) for i, n in enumerate((400, 700, 550))]
    for i in (0, 2):  # the padded frames
        assert _origin_pixel(T_GT @ phis[i], K, 0.5, (H, W), min_depth=1.0) is not None
    batched = cascade.run(images, points, K, T_GT @ phis)
    alone = [cascade.run(images[i:i + 1], points[i:i + 1], K, T_GT @ phis[i]) for i in range(3)]
    for i in range(3):
        for model in models:  # calls: the batch, then frame 0, 1, 2 alone
            torch.testing.assert_close(model.seen_depths[0][i], model.seen_depths[1 + i][0], atol=0, rtol=0)
        torch.testing.assert_close(batched.T[:, i], alone[i].T[:, 0], atol=1e-12, rtol=0)


def test_padded_batch_gives_the_same_network_inputs():
    """A real (untrained) RegNet: padding points must not change the inputs the network sees, nor its estimates.
    T_init puts the LiDAR origin, where the padding lies, in view (1.1 m in front, inside the image)."""
    prep = Preprocessing(crop=(H, W), scale=0.5, densify_kernel=3, min_depth=1.0)
    model = RegNet(input_size=prep.network_size((H, W)), width=0.125).eval()
    spies = [InputSpy(model), InputSpy(model)]
    cascade = Cascade([Expert.from_model(s, prep) for s in spies])
    images = [_image(i) for i in range(2)]
    points = [_points(n, i) for i, n in enumerate((300, 900))]
    T_init = T_GT @ params_to_se3(torch.tensor([0.05, -0.03, 0.02, 1.4, 0.05, -0.1], dtype=torch.float64))
    assert _origin_pixel(T_init, K, prep.scale, (H, W), prep.min_depth) is not None
    batched = cascade.run(images, points, K, T_init)
    for i in range(2):
        alone = cascade.run(images[i:i + 1], points[i:i + 1], K, T_init)
        for spy in spies:  # calls: the batch, then frame 0, then frame 1
            torch.testing.assert_close(spy.images[1 + i][0], spy.images[0][i], atol=0, rtol=0)
            torch.testing.assert_close(spy.depths[1 + i][0], spy.depths[0][i], atol=0, rtol=0)
        torch.testing.assert_close(batched.T[:, i], alone.T[:, 0], atol=1e-5, rtol=1e-5)


def test_each_expert_gets_its_own_network_size(monkeypatch):
    spy = ProjectionSpy(monkeypatch)
    experts, models = [], []
    for scale in (0.5, 0.25):
        prep = Preprocessing(crop=(H, W), scale=scale, densify_kernel=1, min_depth=1.0)
        m = OracleExpert(spy, T_GT, 20.0, 1.5, 0.5, prep.network_size((H, W)))
        models.append(m)
        experts.append(Expert.from_model(m, prep))
    _run(Cascade(experts), PHI, batch=2)
    assert models[0].seen_shapes == [((2, 3, 32, 100), (2, 1, 32, 100))]
    assert models[1].seen_shapes == [((2, 3, 16, 50), (2, 1, 16, 50))]


def test_each_stage_projects_and_densifies_with_its_own_experts_preprocessing():
    """Stage k's depth image is densify(project_inverse_depth(points, K scaled to its size, T, its size, its
    min_depth), its kernel) and its image the crop resized to its size, whatever the other experts use.
    Consecutive experts differ in one setting each (densify kernel, min_depth, scale), and the expected
    inputs differ with it, so a stage that used another expert's setting would fail."""
    preps = [Preprocessing((H, W), 0.5, 1, 1.0), Preprocessing((H, W), 0.5, 5, 1.0),
             Preprocessing((H, W), 0.5, 5, 12.0), Preprocessing((H, W), 0.25, 5, 12.0)]
    spies = [InputSpy() for _ in preps]  # identity φ̂: every stage projects with T_init
    cascade = Cascade([Expert.from_model(s, p) for s, p in zip(spies, preps, strict=True)])
    images = [_image(i) for i in range(2)]
    points = [_points(n, i) for i, n in enumerate((400, 700))]
    T_init = T_GT @ params_to_se3(torch.tensor([[0.1, -0.05, 0.08, 0.3, -0.2, 0.1],
                                                [-0.05, 0.1, -0.1, -0.4, 0.3, -0.1]], dtype=torch.float64))
    cascade.run(images, points, K, T_init)
    previous = None
    for spy, p in zip(spies, preps, strict=True):
        size = network_size((H, W), p.scale)
        K_net = torch.from_numpy(scale_intrinsics(K, p.scale, (H, W)))
        assert len(spy.depths) == 1 and spy.depths[0].shape == (2, 1, *size)
        expected = []
        for i in range(2):
            sparse = project_inverse_depth(torch.from_numpy(points[i]), K_net, T_init[i], size,
                                           min_depth=p.min_depth)
            expected.append(densify(sparse, p.densify_kernel))
            torch.testing.assert_close(spy.depths[0][i, 0], expected[i], atol=0, rtol=0)
            image = cv2.resize(images[i], size[::-1], interpolation=cv2.INTER_AREA)
            torch.testing.assert_close(spy.images[0][i], torch.from_numpy(image).permute(2, 0, 1) / 255.0,
                                       atol=0, rtol=0)
        expected = torch.stack(expected)
        assert (expected > 0).float().mean() > 0.05  # a depth image with something in it
        if previous is not None and previous.shape == expected.shape:
            assert not torch.equal(previous, expected)  # the setting that changed shows
        previous = expected


def test_stages_get_the_inputs_the_datamodule_trains_on(tiny_synthetic_root):
    """Train/serve consistency: for the same frame and T_init, each stage gets the image and depth image that
    CalibrationDataModule with that expert's settings gives in training (the preprocessing as a checkpoint
    stores it: the DataModule's hyperparameters)."""
    settings = [{"scale": 0.2, "densify_kernel": 1, "min_depth": 1.0},
                {"scale": 0.2, "densify_kernel": 5, "min_depth": 1.0},
                {"scale": 0.2, "densify_kernel": 5, "min_depth": 8.0},
                {"scale": 0.1, "densify_kernel": 3, "min_depth": 2.0}]
    modules = [CalibrationDataModule(root=str(tiny_synthetic_root), val=["2011_09_26/2011_09_26_drive_0001_sync"],
                                     crop=(370, 1224), max_rotation_deg=10.0, max_translation_m=1.0, **s)
               for s in settings]
    for dm in modules:
        dm.setup("validate")
    samples = [[dm.datasets["val"][i] for i in range(2)] for dm in modules]
    T_init = torch.stack([s["T_init"] for s in samples[0]])
    for other in samples[1:]:  # one seed: the same φ for every setting
        torch.testing.assert_close(torch.stack([s["T_init"] for s in other]), T_init, atol=0, rtol=0)
    spies = [InputSpy() for _ in modules]
    cascade = Cascade([Expert.from_model(spy, Preprocessing.from_mapping(dm.hparams, "datamodule"))
                       for spy, dm in zip(spies, modules, strict=True)])
    frames = [modules[0].datasets["val"].frame(i) for i in range(2)]
    assert len(frames[0].points) != len(frames[1].points)  # a padded batch
    cascade.run_frames(frames, T_init)
    for k, (spy, sample) in enumerate(zip(spies, samples, strict=True)):
        for i in range(2):
            torch.testing.assert_close(spy.images[0][i], sample[i]["image"], atol=0, rtol=0, msg=f"stage {k}")
            torch.testing.assert_close(spy.depths[0][i], sample[i]["depth"], atol=0, rtol=0, msg=f"stage {k}")
        if k:  # the setting that changed shows
            previous = samples[k - 1][0]["depth"]
            assert previous.shape != sample[0]["depth"].shape or not torch.equal(previous, sample[0]["depth"])


def test_experts_must_share_the_crop(monkeypatch):
    spy = ProjectionSpy(monkeypatch)
    a = Preprocessing(crop=(H, W), scale=0.5, densify_kernel=3, min_depth=1.0)
    b = Preprocessing(crop=(H, W - 10), scale=0.5, densify_kernel=3, min_depth=1.0)
    experts = [Expert.from_model(OracleExpert(spy, T_GT, 20, 1.5, 1, (32, 100)), a, name="first"),
               Expert.from_model(OracleExpert(spy, T_GT, 10, 1.0, 1, (32, 95)), b, name="second")]
    with pytest.raises(CascadeError, match="'second'.*crop \\(64, 190\\).*share the crop"):
        Cascade(experts)


def test_images_of_another_size_are_refused(monkeypatch):
    spy = ProjectionSpy(monkeypatch)
    cascade, _ = _oracle_cascade(spy, gain=1.0)
    with pytest.raises(ValueError, match="crop=cascade.crop"):
        cascade.run([np.zeros((H + 2, W, 3), np.uint8)], [_points(10, 0)], K, T_GT)


# ------------------------------------------------------------------------------------- cascade files


def _save_expert(path, rot=20.0, trans=1.5, representation="dual_quaternion", crop=(H, W), scale=0.5,
                 datamodule=True):
    prep = Preprocessing(crop=crop, scale=scale, densify_kernel=3, min_depth=1.0)
    model = RegNet(representation=representation, max_rotation_deg=rot, max_translation_m=trans,
                   input_size=prep.network_size(crop), width=0.125)
    checkpoint = {"hyper_parameters": dict(model.hparams), "state_dict": model.state_dict()}
    if datamodule:
        checkpoint["datamodule_hyper_parameters"] = {"crop": list(crop), "scale": scale, "densify_kernel": 3,
                                                     "min_depth": 1.0, "batch_size": 4}
    torch.save(checkpoint, path)
    return path


def _write(path, text):
    path.write_text(text)
    return path


def test_from_yaml_loads_experts_with_their_preprocessing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _save_expert(tmp_path / "e1.ckpt", 20, 1.5, scale=0.5)
    _save_expert(tmp_path / "e2.ckpt", 10, 1.0, scale=0.4)
    path = _write(tmp_path / "c.yaml", "name: two\nrepresentation: dual_quaternion\nexperts:\n"
                  "  - e1.ckpt\n  - {name: second, checkpoint: e2.ckpt}\n")
    cascade = Cascade.from_yaml(path)
    assert cascade.name == "two" and cascade.crop == (H, W)
    assert [e.name for e in cascade.experts] == ["20deg_1.5m", "second"]
    assert [e.preprocessing.scale for e in cascade.experts] == [0.5, 0.4]
    assert [e.input_size for e in cascade.experts] == [(32, 100), (26, 80)]
    result = cascade.run([_image(0)], [_points(300, 0)], K, T_GT)
    assert result.T.shape == (3, 1, 4, 4) and torch.isfinite(result.T).all()


def test_from_yaml_resolves_an_mlflow_runs_uri(tmp_path, monkeypatch):
    import mlflow

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("t", artifact_location=(tmp_path / "artifacts").as_uri())
    run = client.create_run(exp)
    (tmp_path / "ckpt").mkdir()
    _save_expert(tmp_path / "ckpt" / "best.ckpt")
    client.log_artifact(run.info.run_id, str(tmp_path / "ckpt" / "best.ckpt"), "checkpoints")
    path = _write(tmp_path / "c.yaml", f"tracking_uri: {uri}\nexperts:\n"
                  f"  - runs:/{run.info.run_id}/checkpoints/best.ckpt\n")
    cascade = Cascade.from_yaml(path)
    assert cascade.experts[0].source == f"runs:/{run.info.run_id}/checkpoints/best.ckpt"


def test_a_runs_uri_without_a_store_creates_no_mlflow_db_regression(tmp_path, monkeypatch):
    # resolving it against the default sqlite:///mlflow.db left an empty mlflow.db in the working directory
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path / "c.yaml", "experts:\n  - runs:/0123456789abcdef/checkpoints/best.ckpt\n")
    with pytest.raises(CascadeError, match=r"there is no MLflow store at sqlite:///mlflow.db"):
        Cascade.from_yaml(path)
    assert not (tmp_path / "mlflow.db").exists()


@pytest.mark.parametrize(("text", "message"), [
    ("experts: [missing.ckpt]\n", r"c.yaml: expert checkpoint not found: missing.ckpt \(relative paths are "
                                  r"taken from the cascade file's folder: not at /.*/missing.ckpt\)$"),
    ("experts: [e1.ckpt]\nrepresentation: euler\n", r"c.yaml: expert e1.ckpt was trained for representation "
                                                     r"'dual_quaternion', but the cascade file says 'euler'"),
    ("experts: [e1.ckpt, crop.ckpt]\n", r"c.yaml: expert '10deg_1m' \(crop.ckpt\) was trained on crop "
                                        r"\(64, 180\).*share the crop"),
    ("experts: [nodm.ckpt]\n", r"nodm.ckpt: the checkpoint stores no DataModule hyperparameters"),
    ("experts: [e1.ckpt\n", r"c.yaml: not valid YAML"),
    # regression: "expert checkpoint not found: …/checkpoints", a folder that is there
    ("experts: [.]\n", r"c.yaml: \. is a folder, not a checkpoint file; it holds .*\.ckpt"),
    ("experts: []\n", r"c.yaml: 'experts' must be a non-empty list"),
    ("checkpoints: [e1.ckpt]\n", r"c.yaml: a cascade file is a mapping with an 'experts' list"),
    ("experts: [e1.ckpt]\nrepresentaton: euler\n", r"c.yaml: unknown key\(s\) \['representaton'\]"),
    ("experts: [bad.ckpt]\n", r"c.yaml: expert bad.ckpt: .*bad.ckpt: cannot read as a checkpoint"),
    # regressions: an unknown key was ignored, a fractional kernel cut to an integer, and a file's
    # preprocessing other than the checkpoint's used without a word
    ("experts: [{checkpoint: nodm.ckpt, preprocessing: {crop: [64, 200], scale: 0.5, densify_kernel: 3, "
     "min_depth: 1.0, dense: 5}}]\n", r"experts\[0\] preprocessing: unknown key\(s\) \['dense'\]"),
    ("experts: [{checkpoint: nodm.ckpt, preprocessing: {crop: [64, 200], scale: 0.5, densify_kernel: 3.7, "
     "min_depth: 1.0}}]\n", r"densify_kernel must be an odd integer, got 3.7"),
    ("experts: [{checkpoint: nodm.ckpt, preprocessing: {crop: [64, 200], scale: 0.5, densify_kernel: .inf, "
     "min_depth: 1.0}}]\n", r"densify_kernel must be an odd integer, got inf"),
    # regressions: a crop of 64.6 rows ran as 64, min_depth inf dropped every point ("too few points"), and a
    # second experts: list replaced the first
    ("experts: [{checkpoint: nodm.ckpt, preprocessing: {crop: [64.6, 200], scale: 0.5, densify_kernel: 3, "
     "min_depth: 1.0}}]\n", r"preprocessing crop must be \[height, width\] in whole pixels, got \[64.6, 200\]"),
    ("experts: [{checkpoint: nodm.ckpt, preprocessing: {crop: [64, 200], scale: 0.5, densify_kernel: 3, "
     "min_depth: .inf}}]\n", r"needs a finite scale > 0, a finite min_depth > 0"),
    # regressions: a bad date and a 400-digit crop raised bare ValueError / OverflowError naming no file
    ("experts: [e1.ckpt]\ncreated: 2024-02-30\n", r"^c.yaml: not valid YAML \(day is out of range for month\)$"),
    ("experts: [{checkpoint: nodm.ckpt, preprocessing: {crop: [64, 200], scale: 1%s, densify_kernel: 3, "
     "min_depth: 1.0}}]\n" % ("0" * 400), r"experts\[0\] preprocessing: bad preprocessing .*\(int too large to convert "
                                          r"to float\)$"),
    ("experts: [e1.ckpt]\nexperts: [nodm.ckpt]\n", r"c.yaml: key 'experts' appears more than once in one mapping "
                                                   r"\(lines 1 and 2\)$"),
    ("experts: [{checkpoint: e1.ckpt, preprocessing: {crop: [64, 200], scale: 0.5, densify_kernel: 5, "
     "min_depth: 1.0}}]\n", r"e1.ckpt: the cascade file's preprocessing .*densify_kernel=5.* differs from the one "
                            r"the checkpoint was trained with, .*densify_kernel=3"),
])
def test_bad_cascade_files_fail_with_a_clear_message(tmp_path, monkeypatch, text, message):
    monkeypatch.chdir(tmp_path)
    _save_expert(tmp_path / "e1.ckpt")
    _save_expert(tmp_path / "crop.ckpt", 10, 1.0, crop=(H, 180))
    _save_expert(tmp_path / "nodm.ckpt", datamodule=False)
    (tmp_path / "bad.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(CascadeError, match=message):
        Cascade.from_yaml(_write(Path("c.yaml"), text))  # relative: the messages name the entries as written


def test_checkpoints_are_found_beside_the_cascade_file_from_any_working_directory_regression(tmp_path,
                                                                                           monkeypatch):
    # relative paths were taken from the working directory: a cascade folder copied to a vehicle and used
    # from a service whose working directory is elsewhere found none of its experts
    bundle = tmp_path / "deploy" / "cascade"
    (bundle / "experts").mkdir(parents=True)
    _save_expert(bundle / "experts" / "e1.ckpt", 20, 1.5)
    _save_expert(tmp_path / "deploy" / "e2.ckpt", 10, 1.0)
    _write(bundle / "c.yaml", "experts: [experts/e1.ckpt, ../e2.ckpt]\n")
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    for path in (bundle / "c.yaml", Path("../deploy/cascade/c.yaml")):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            cascade = Cascade.from_yaml(path)
        assert [Path(e.source).resolve() for e in cascade.experts] == \
            [bundle / "experts" / "e1.ckpt", tmp_path / "deploy" / "e2.ckpt"]
        assert set(cascade.input_files()) >= {Path(e.source) for e in cascade.experts}
    assert cascade.experts[1].source == "../deploy/e2.ckpt"  # short, for reports


def test_a_path_from_the_working_directory_of_an_older_file_is_used_with_a_warning(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "experts").mkdir(parents=True)
    _save_expert(tmp_path / "runs" / "experts" / "e1.ckpt")
    path = Path("runs/experts/offline.yaml")
    _write(path, "experts: [runs/experts/e1.ckpt, e1.ckpt, runs/experts/e1.ckpt]\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cascade = Cascade.from_yaml(path)
    assert [str(w.message) for w in caught] == [  # one for the file, not one per expert
        "runs/experts/offline.yaml: 2 of 3 expert checkpoints were found from the working directory, not beside "
        "the cascade file, as earlier versions wrote them; relative paths are taken from the file's folder, "
        "runs/experts, so write them from there: e1.ckpt, e1.ckpt"]
    assert [e.source for e in cascade.experts] == ["runs/experts/e1.ckpt", "runs/experts/e1.ckpt",
                                                   "runs/experts/e1.ckpt"]


def test_a_missing_checkpoint_names_where_it_was_looked_for(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    _save_expert(tmp_path / "e1.ckpt")  # from the working directory: not where the file says
    path = _write(tmp_path / "sub" / "c.yaml", "experts: [e2.ckpt]\n")
    with pytest.raises(CascadeError) as err:
        Cascade.from_yaml(path)
    assert str(err.value) == (f"{path}: expert checkpoint not found: e2.ckpt (relative paths are taken from the "
                              f"cascade file's folder: not at {tmp_path / 'sub' / 'e2.ckpt'}, nor from the working "
                              f"directory {tmp_path}, as earlier versions took them)")
    with pytest.raises(CascadeError, match=r"c.yaml: expert checkpoint not found: /nowhere/e1.ckpt$"):
        Cascade.from_yaml(_write(tmp_path / "c.yaml", "experts: [/nowhere/e1.ckpt]\n"))


def test_a_symlinked_cascade_file_names_checkpoints_from_its_target(tmp_path, monkeypatch):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    _save_expert(bundle / "e1.ckpt")
    _write(bundle / "offline.yaml", "experts: [e1.ckpt]\n")
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "current.yaml").symlink_to(bundle / "offline.yaml")
    monkeypatch.chdir(tmp_path / "work")
    cascade = Cascade.from_yaml("current.yaml")
    assert Path(cascade.experts[0].source).resolve() == bundle / "e1.ckpt"


def test_missing_cascade_file(tmp_path):
    with pytest.raises(CascadeError, match="nope.yaml: cascade file not found"):
        Cascade.from_yaml(tmp_path / "nope.yaml")


def test_the_shipped_cascade_files_say_how_their_experts_are_made_regression():
    """`--cascade conf/cascade/offline.yaml` (the help's example) on a fresh checkout only said "not found"."""
    if (REPO / "runs" / "experts").exists():
        pytest.skip("this checkout has trained experts")
    with pytest.raises(CascadeError, match=r"\); `make experts` trains them \(after `make demo`: runs/demo/offline"):
        Cascade.from_yaml(REPO / "conf" / "cascade" / "offline.yaml")


def test_a_folder_or_a_checkpoint_given_as_the_cascade_file_is_named_regression(tmp_path):
    """`--cascade runs/demo` said "cascade file not found" of a folder that exists, and `--cascade best.ckpt`
    "not UTF-8 text (byte 0x80 at offset 64)" (found by a README walkthrough)."""
    _save_expert(tmp_path / "e1.ckpt")
    with pytest.raises(CascadeError, match=r"e1.ckpt: is a checkpoint, not a cascade file; .*`experts: \[e1.ckpt\]`"):
        Cascade.from_yaml(tmp_path / "e1.ckpt")
    (tmp_path / "stage1.pt2").write_bytes(b"PK")
    with pytest.raises(CascadeError, match=r"stage1.pt2: is a torch or ONNX file, not a cascade file"):
        Cascade.from_yaml(tmp_path / "stage1.pt2")
    with pytest.raises(CascadeError, match=r"is a folder, not a cascade file \(a YAML naming the experts\)$"):
        Cascade.from_yaml(tmp_path)
    _write(tmp_path / "offline.yaml", "experts: [e1.ckpt]\n")
    _write(tmp_path / "online.yaml", "experts: [e1.ckpt]\n")
    with pytest.raises(CascadeError, match="the cascade files in it: offline.yaml, online.yaml"):
        Cascade.from_yaml(tmp_path)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_run_matches_cpu():
    prep = Preprocessing(crop=(H, W), scale=0.5, densify_kernel=3, min_depth=1.0)
    model = RegNet(input_size=prep.network_size((H, W)), width=0.125).eval()
    images, points = [_image(i) for i in range(2)], [_points(n, i) for i, n in enumerate((300, 900))]
    T_init = (T_GT @ PHI).expand(2, 4, 4)
    cpu = Cascade([Expert.from_model(model, prep)] * 2).run(images, points, K, T_init)
    gpu = Cascade([Expert.from_model(model, prep)] * 2, device="cuda").run(images, points, K, T_init)
    assert gpu.T.device.type == "cpu"
    torch.testing.assert_close(gpu.T, cpu.T, atol=1e-4, rtol=1e-4)


def test_inputs_a_library_user_gets_wrong_are_refused_by_name_regression(monkeypatch):
    """A float image in [0, 1] or a 16-bit one was divided by 255 like 8-bit data (estimates 0.16 and 89 off, no
    error), a grey image was a torch permute error, one image without a list was "370 images", a NaN or non-rigid
    T_init gave a NaN or nonsense estimate, an empty scan an estimate; a frame whose T_init leaves no point in
    the image (an identity T) was answered without a word."""
    cascade, _ = _oracle_cascade(ProjectionSpy(monkeypatch), gain=1.0)
    image, points = _image(0), _points(600, 0)
    T = T_GT @ PHI
    for images, message in [([image.astype(np.float32) / 255], r"images\[0\] must be H×W×3 uint8 RGB, got float32"),
                            ([image.astype(np.uint16)], r"images\[0\] must be H×W×3 uint8 RGB, got uint16"),
                            ([image[..., 0]], r"images\[0\] must be H×W×3 uint8 RGB, got uint8 \(64, 200\)"),
                            (image, r"images is one image \(64, 200, 3\); pass a list")]:
        with pytest.raises(ValueError, match=message):
            cascade.run(images, [points], K, T)
    with pytest.raises(ValueError, match=r"points\[0\] holds no point"):
        cascade.run([image], [np.zeros((0, 4), np.float32)], K, T)
    for bad, message in [(torch.full((4, 4), math.nan), "T_init contains NaN or inf"),
                         (2 * T, "T_init is not a rigid transform")]:
        with pytest.raises(ValueError, match=message):
            cascade.run([image], [points], K, bad)
    far = T_GT @ params_to_se3(torch.tensor([0, 0, 0, -100.0, 0, 0], dtype=torch.float64))  # all points behind
    with pytest.warns(UserWarning, match=r"Cascade.run: frame\(s\) \[0\] have fewer than 500 LiDAR points in the "):
        assert cascade.run([image], [points], K, far).points_in_view == [0]
    # regression: run_frames (frames of a data source) said nothing of a T_init that puts no point in the image
    frame = Frame(image, points, K, T_GT.numpy(), "f/0")
    with pytest.warns(UserWarning, match=r"Cascade.run_frames: frame\(s\) \[0\] have fewer than 500 LiDAR points"):
        assert cascade.run_frames([frame], far).points_in_view == [0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cascade.run_frames([frame], far, warn=False).points_in_view == [0]
        assert cascade.run_frames([frame], warn=False).points_in_view == \
            cascade.run([image], [points], K, T_GT, warn=False).points_in_view != [0]
    with pytest.raises(ValueError, match="run_frames: no frames"):
        cascade.run_frames([])
    with pytest.raises(CascadeError, match="stage 1 is a RegNet, not an Expert; wrap a model with Expert.from_model"):
        Cascade([RegNet(input_size=(32, 100), width=0.125)])


def test_the_result_records_each_stages_own_phi_not_its_inverse(monkeypatch):
    """CascadeResult.phi[k] is the φ̂ stage k predicted, T[k] = T[k-1] · φ̂_k⁻¹ (the experts here return the
    clipped half of the remaining decalibration, so each φ̂ is known independently)."""
    spy = ProjectionSpy(monkeypatch)
    cascade, models = _oracle_cascade(spy, gain=0.5)
    result = _run(cascade, PHI)
    T = T_GT @ PHI
    for k, model in enumerate(models):
        phi = params_to_se3(0.5 * se3_to_params(se3_inverse(T_GT) @ T).clamp(-model.limit, model.limit))
        torch.testing.assert_close(result.phi[k, 0], phi, atol=1e-12, rtol=0)
        torch.testing.assert_close(result.T[k + 1], result.T[k] @ se3_inverse(result.phi[k]), atol=1e-12, rtol=0)
        T = T @ se3_inverse(phi)


def test_each_frame_of_a_batch_is_projected_with_its_own_intrinsics():
    """K may be B×3×3 (frames of two cameras, or a crop per frame): frame i's depth image must use K[i], scaled
    to the network size, not the first frame's K."""
    from regnet_pl.projection import points_in_view

    prep = Preprocessing((H, W), 0.5, 3, 1.0)
    spy = InputSpy()  # identity φ̂
    cascade = Cascade([Expert.from_model(spy, prep)])
    K2 = K.copy()
    K2[0, 0], K2[0, 2], K2[1, 2] = 120.0, 90.0, 36.0
    Ks = np.stack([K, K2])
    points = [_points(600, 0), _points(600, 1)]
    result = cascade.run([_image(0), _image(1)], points, Ks, T_GT)
    size = network_size((H, W), prep.scale)
    for i in range(2):
        K_net = torch.from_numpy(scale_intrinsics(Ks[i], prep.scale, (H, W)))
        expected = densify(project_inverse_depth(torch.from_numpy(points[i]), K_net, T_GT, size, min_depth=1.0), 3)
        assert (expected > 0).any()
        torch.testing.assert_close(spy.depths[0][i, 0], expected, atol=0, rtol=0)
    other = densify(project_inverse_depth(torch.from_numpy(points[1]), torch.from_numpy(
        scale_intrinsics(K, prep.scale, (H, W))), T_GT, size, min_depth=1.0), 3)
    assert not torch.equal(other, spy.depths[0][1, 0])  # the two cameras' images differ
    # the in-view counts too use each frame's own K (at full size)
    assert result.points_in_view == [points_in_view(points[i][:, :3], Ks[i], T_GT, (H, W), 1.0) for i in range(2)]


def test_points_in_view_counts_with_the_first_experts_min_depth():
    """CascadeResult.points_in_view: points under H_init at the first expert's min_depth or farther (the one the
    first stage projects with), not a later expert's."""
    from regnet_pl.projection import points_in_view

    spies = [InputSpy(), InputSpy()]
    preps = [Preprocessing((H, W), 0.5, 3, 1.0), Preprocessing((H, W), 0.5, 3, 15.0)]
    cascade = Cascade([Expert.from_model(s, p) for s, p in zip(spies, preps, strict=True)])
    points = _points(600, 0)
    counts = cascade.run([_image(0)], [points], K, T_GT).points_in_view
    near, far = (points_in_view(points[:, :3], K, T_GT, (H, W), d) for d in (1.0, 15.0))
    assert far < near  # the scan reaches 4-40 m: the two depths count differently
    assert counts == [near]


def test_a_t_init_rounded_to_4_decimals_is_taken():
    """_rigid_batch's tolerance is the calibration loaders' (1e-4): a calib.yaml T_init written to 4 decimals is
    a rigid transform to that precision and must run, not be refused as non-rigid."""
    cascade = Cascade([Expert.from_model(InputSpy(), Preprocessing((H, W), 0.5, 3, 1.0))])
    T = T_GT @ params_to_se3(torch.tensor([0.0123, -0.0456, 0.0789, 0.1, -0.05, 0.02], dtype=torch.float64))
    rounded = torch.round(T * 1e4) / 1e4
    assert not torch.equal(rounded, T)
    result = cascade.run([_image(0)], [_points(600, 0)], K, rounded)
    torch.testing.assert_close(result.T[0, 0], rounded, atol=0, rtol=0)


def test_final_is_the_last_stages_estimate_when_every_stage_moves_it(monkeypatch):
    """CascadeResult.final is T[S], after the last expert: with experts that halve the remaining error every stage
    moves the estimate, so the estimate before the last stage (T[S-1]) differs from it."""
    spy = ProjectionSpy(monkeypatch)
    cascade, models = _oracle_cascade(spy, gain=0.5)
    result = _run(cascade, PHI)
    T = T_GT @ PHI
    for model in models:  # the recursion written out, as in test_stages_compose_in_order_and_strictly_improve
        params = se3_to_params(se3_inverse(T_GT) @ T).clamp(-model.limit, model.limit)
        T = T @ se3_inverse(params_to_se3(0.5 * params))
    torch.testing.assert_close(result.final[0], T, atol=1e-12, rtol=0)
    assert not torch.allclose(result.T[-2, 0], T, atol=1e-6)
    # the estimated decalibration after the last stage: inverse(Ĥ)·H_init
    torch.testing.assert_close(result.decalibration()[-1, 0], se3_inverse(T) @ T_GT @ PHI, atol=1e-12, rtol=0)


@pytest.mark.parametrize(("values", "message"), [
    ({"scale": 0.0, "densify_kernel": 3, "min_depth": 1.0}, "needs a finite scale > 0"),
    ({"scale": 0.5, "densify_kernel": 3, "min_depth": 0.0}, "a finite min_depth > 0"),
    ({"scale": 0.5, "densify_kernel": 4, "min_depth": 1.0}, "an odd densify_kernel"),
    ({"scale": 0.5, "densify_kernel": 0, "min_depth": 1.0}, "an odd densify_kernel"),
    ({"crop": [0, 200], "scale": 0.5, "densify_kernel": 3, "min_depth": 1.0}, r"crop must be \[height, width\]"),
    ({"crop": [64, 200, 3], "scale": 0.5, "densify_kernel": 3, "min_depth": 1.0}, r"crop must be \[height, width\]"),
    ({"crop": "64,200", "scale": 0.5, "densify_kernel": 3, "min_depth": 1.0}, r"crop must be \[height, width\]"),
    ({"scale": 0.5, "min_depth": 1.0}, "preprocessing lacks densify_kernel"),
])
def test_preprocessing_out_of_its_bounds_is_refused_by_name(values, message):
    """Preprocessing.from_mapping: a scale or min_depth of 0, an even or zero densify kernel and a crop that is not
    two positive whole numbers are refused, naming where they came from; the bounds themselves are taken."""
    with pytest.raises(CascadeError, match=f"^here: .*{message}"):
        Preprocessing.from_mapping(values, "here")
    assert Preprocessing.from_mapping({"crop": [1, 1], "scale": 1e-3, "densify_kernel": 1, "min_depth": 1e-3},
                                      "here") == Preprocessing((1, 1), 1e-3, 1, 1e-3)


def test_an_uncropped_expert_of_another_input_size_is_refused_when_the_frames_come():
    """An expert trained without a crop (crop None) can only be checked against the frames: images whose network
    size at its scale is not the model's input_size are refused by name, not fed to it."""
    model = InputSpy()
    model.hparams = {"input_size": (32, 99)}  # 64×200 at 0.5 is 32×100
    cascade = Cascade([Expert.from_model(model, Preprocessing(None, 0.5, 3, 1.0), name="wide")])
    with pytest.raises(ValueError, match=r"images of 64×200 at scale 0.5 give \(32, 100\), but expert 'wide' "
                                         r"\(<memory>\) takes \(32, 99\)"):
        cascade.run([_image(0)], [_points(600, 0)], K, T_GT)
    assert model.depths == []
    model.hparams = {"input_size": (32, 100)}
    Cascade([Expert.from_model(model, Preprocessing(None, 0.5, 3, 1.0))]).run([_image(0)], [_points(600, 0)], K, T_GT,
                                                                              warn=False)
    assert len(model.depths) == 1


def test_a_checkpoint_whose_input_size_does_not_match_its_crop_and_scale_is_refused(tmp_path):
    """from_checkpoint: a model of input_size 32×100 whose DataModule says crop 64×180 at 0.5 (32×90) is refused,
    naming the file, the model's size and the one its preprocessing gives."""
    path = _save_expert(tmp_path / "e.ckpt")
    state = torch.load(path, map_location="cpu", weights_only=True)
    state["datamodule_hyper_parameters"]["crop"] = [H, 180]
    torch.save(state, path)
    with pytest.raises(CascadeError, match=rf"{path}: model input_size \(32, 100\) does not match its preprocessing "
                                           r"\(crop \(64, 180\) × scale 0.5 = \(32, 90\)\)"):
        Expert.from_checkpoint(path)


def test_a_larger_translation_range_after_a_smaller_one_is_warned_of(monkeypatch):
    """Experts go from large to small ranges: a later expert of a larger rotation or a larger translation range (the
    stages swapped in the cascade file) is warned of; equal ranges are not."""
    spy = ProjectionSpy(monkeypatch)
    with pytest.warns(UserWarning, match=r"expert '5deg_1m' has a larger range \(5.0, 1.0\) than the stage before it "
                                         r"\(10.0, 0.5\)"):
        _oracle_cascade(spy, 1.0, ranges=[(10.0, 0.5), (5.0, 1.0)])
    with pytest.warns(UserWarning, match=r"larger range \(20.0, 0.2\) than the stage before it \(10.0, 0.5\)"):
        _oracle_cascade(spy, 1.0, ranges=[(10.0, 0.5), (20.0, 0.2)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _oracle_cascade(spy, 1.0, ranges=[(10.0, 0.5), (10.0, 0.5), (5.0, 0.2)])


def test_run_frames_refuses_a_nan_or_non_rigid_t_init_by_name():
    """run_frames with a caller's T_init checks it as run does: a NaN or scaled T_init gave a NaN or nonsense
    estimate; the frames' own T_cam_velo (the default) is taken."""
    cascade = Cascade([Expert.from_model(InputSpy(), Preprocessing((H, W), 0.5, 3, 1.0))])
    frame = Frame(_image(0), _points(600, 0), K, T_GT.numpy(), "f/0")
    for bad, message in [(torch.full((4, 4), math.nan), "T_init contains NaN or inf"),
                         (2 * T_GT, "T_init is not a rigid transform")]:
        with pytest.raises(ValueError, match=message):
            cascade.run_frames([frame], bad, warn=False)
    torch.testing.assert_close(cascade.run_frames([frame], warn=False).T[0, 0], T_GT, atol=0, rtol=0)


def test_a_frame_with_exactly_min_points_in_view_is_not_warned_of():
    """The warning is for fewer than MIN_POINTS_IN_VIEW points in the image: exactly that many is enough, one
    fewer is not."""
    from regnet_pl.projection import MIN_POINTS_IN_VIEW

    cascade = Cascade([Expert.from_model(InputSpy(), Preprocessing((H, W), 0.5, 3, 1.0))])
    rng = np.random.default_rng(0)
    # points straight ahead of the camera (LiDAR +x), 10-20 m: all in view under T_GT
    ahead = np.stack([rng.uniform(10, 20, MIN_POINTS_IN_VIEW), rng.uniform(-0.5, 0.5, MIN_POINTS_IN_VIEW),
                      rng.uniform(-0.2, 0.2, MIN_POINTS_IN_VIEW), np.zeros(MIN_POINTS_IN_VIEW)], 1).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cascade.run([_image(0)], [ahead], K, T_GT).points_in_view == [MIN_POINTS_IN_VIEW]
    with pytest.warns(UserWarning, match=rf"frame\(s\) \[0\] have fewer than {MIN_POINTS_IN_VIEW}"):
        assert cascade.run([_image(0)], [ahead[1:]], K, T_GT).points_in_view == [MIN_POINTS_IN_VIEW - 1]


def test_run_frames_starts_each_frame_from_its_own_t_cam_velo_and_k():
    """Frames of two rigs in one batch: without T_init each frame starts from, is projected with and is counted in
    view with its own T_cam_velo and K, not the first frame's."""
    from regnet_pl.projection import points_in_view

    spy = InputSpy()  # identity φ̂: the estimate stays T_init
    cascade = Cascade([Expert.from_model(spy, Preprocessing((H, W), 0.5, 3, 1.0))])
    other = T_GT @ params_to_se3(torch.tensor([0.0, 0.0, 0.4, 0.3, -0.2, 0.1], dtype=torch.float64))
    K2 = K.copy()
    K2[0, 0], K2[0, 2], K2[1, 2] = 120.0, 90.0, 36.0
    frames = [Frame(_image(0), _points(600, 0), K, T_GT.numpy(), "f/0"),
              Frame(_image(1), _points(600, 1), K2, other.numpy(), "f/1")]
    result = cascade.run_frames(frames, warn=False)
    torch.testing.assert_close(result.T[0], torch.stack([T_GT, other]), atol=0, rtol=0)
    torch.testing.assert_close(result.T[-1], torch.stack([T_GT, other]), atol=0, rtol=0)
    K_net = torch.from_numpy(scale_intrinsics(K2, 0.5, (H, W)))
    expected = densify(project_inverse_depth(torch.from_numpy(frames[1].points), K_net, other, (32, 100),
                                             min_depth=1.0), 3)
    torch.testing.assert_close(spy.depths[0][1, 0], expected, atol=0, rtol=0)
    own = points_in_view(frames[1].points[:, :3], K2, other, (H, W), 1.0)
    assert result.points_in_view == [points_in_view(frames[0].points[:, :3], K, T_GT, (H, W), 1.0), own]
    assert own != points_in_view(frames[1].points[:, :3], K2, T_GT, (H, W), 1.0)  # the rig's T shows in the count


def test_a_batch_of_mismatched_or_mixed_size_inputs_is_refused_by_name(monkeypatch):
    """prepare: fewer point clouds than images, or images of two sizes in one batch, are refused with what is
    wrong, not a zip or stack error deep inside; an expert returning φ̂ of the wrong shape is named."""
    cascade = Cascade([Expert.from_model(InputSpy(), Preprocessing(None, 0.5, 3, 1.0), name="one")])
    with pytest.raises(ValueError, match=r"need as many point clouds as images \(>= 1\), got 1 and 2"):
        cascade.run([_image(0), _image(1)], [_points(600, 0)], K, T_GT)
    small = np.zeros((H, W - 2, 3), np.uint8)
    with pytest.raises(ValueError, match=r"all images of a batch must have one size, got \[\(64, 198\), \(64, 200\)\]"):
        cascade.run([_image(0), small], [_points(600, 0), _points(600, 1)], K, T_GT)

    class Flat(InputSpy):
        def predict_phi(self, image, depth):
            return torch.zeros(image.shape[0], 6, dtype=torch.float64)

    bad = Cascade([Expert.from_model(Flat(), Preprocessing((H, W), 0.5, 3, 1.0), name="flat")])
    with pytest.raises(ValueError, match=r"expert 'flat' \(<memory>\) returned φ̂ of shape \(1, 6\), "
                                         r"expected \(1, 4, 4\)"):
        bad.run([_image(0)], [_points(600, 0)], K, T_GT, warn=False)


def test_describe_reports_each_experts_own_range_and_preprocessing():
    """Expert.describe / Cascade.describe (the results JSON and MLflow params): every field from its own value, the
    ranges in ° and m, the preprocessing the stage ran with."""
    model = InputSpy()
    model.hparams = {"max_rotation_deg": 10, "max_translation_m": 0.25, "representation": "euler_range", "f": 50,
                     "input_size": [16, 50]}
    expert = Expert.from_model(model, Preprocessing((H, W), 0.25, 5, 2.0), source="e.ckpt")
    assert Cascade([expert], name="c").describe() == {"name": "c", "file": "<memory>", "crop": [H, W], "experts": [{
        "name": "10deg_0.25m", "source": "e.ckpt", "representation": "euler_range", "f": 50.0,
        "max_rotation_deg": 10.0, "max_translation_m": 0.25, "input_size": [16, 50], "crop": [H, W], "scale": 0.25,
        "densify_kernel": 5, "min_depth": 2.0, "sha256": None, "fit_run_id": None}]}


def test_the_cascade_files_tracking_uri_fetches_its_experts_and_a_download_must_hold_one_checkpoint(tmp_path,
                                                                                                   monkeypatch):
    """runs:/ URIs are fetched from the file's own tracking_uri (not the caller's, nor ./mlflow.db), and a download
    that is a folder (an MLflow model) holding two .ckpt files is refused, not read as the first of them."""
    import mlflow.artifacts

    monkeypatch.chdir(tmp_path)
    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "m.db").write_bytes(b"")
    (tmp_path / "mlflow.db").write_bytes(b"")  # the default store, which must not be asked
    asked, ckpts = [], ["a.ckpt"]

    def download(artifact_uri, dst_path, tracking_uri):
        asked.append(tracking_uri)
        folder = Path(dst_path) / "model"
        folder.mkdir()
        for name in ckpts:
            _save_expert(folder / name)
        return str(folder)

    monkeypatch.setattr(mlflow.artifacts, "download_artifacts", download)
    path = _write(tmp_path / "c.yaml", f"tracking_uri: sqlite:///{tmp_path / 'store' / 'm.db'}\n"
                                       "experts: ['models:/e1/1']\n")
    cascade = Cascade.from_yaml(path, tracking_uri="sqlite:///elsewhere.db")
    assert asked == [f"sqlite:///{tmp_path / 'store' / 'm.db'}"] and cascade.experts[0].source == "models:/e1/1"
    ckpts.append("b.ckpt")
    with pytest.raises(CascadeError, match=r"c.yaml: models:/e1/1 holds 2 .ckpt files, expected exactly one"):
        Cascade.from_yaml(path)
