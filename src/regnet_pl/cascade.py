"""Iterative refinement with expert networks (paper Sec. III-C, IV-C): the cascade.

Each stage re-projects the LiDAR points with the current estimate, at its own expert's network
resolution and with its own preprocessing, and applies the expert's prediction:
``Ĥ ← Ĥ · φ̂⁻¹`` (Ĥ = H_init before the first stage). Conventions as in :mod:`regnet_pl.geometry`:
``T_cam_velo`` maps LiDAR points (metres) into the camera frame, φ acts in the LiDAR frame.

A cascade file (``conf/cascade/*.yaml``) names its experts in stage order::

    name: offline
    representation: dual_quaternion      # optional: every expert must have been trained for it
    tracking_uri: sqlite:///mlflow.db    # optional: resolves runs:/ and models:/ URIs (else the caller's)
    experts:
      - experts/e1_20deg_1.5m/checkpoints/best.ckpt           # path, relative to this file's folder
      - name: e2                                               # or a mapping
        checkpoint: runs:/<run_id>/checkpoints/best.ckpt       # MLflow artifact / model URIs work too
        preprocessing: {crop: [370, 1224], scale: 0.25, densify_kernel: 3, min_depth: 1.0}

Relative checkpoint paths are taken from the cascade file's folder (a symlinked file's: the target's), so a
folder holding the file and its experts (what ``regnet experts`` writes) can be copied to another machine and
used from any working directory. Files written before this rule named paths from the working directory: such
a path, missing beside the file but present from the working directory, is still used, with a warning.

Preprocessing (crop, scale, densify kernel, minimum depth) comes from each expert's checkpoint (the
DataModule's hyperparameters Lightning stores in it), so an expert trained at scale 0.25 sees a 0.25-scale
projection. A ``preprocessing`` mapping in the cascade file is only needed for checkpoints that lack them;
for one that has them it must agree (a checkpoint knows only the inputs it was trained on).

One input for the whole cascade: all experts must share the crop (frames are cropped once, by the
source: ``open_source(path, crop=cascade.crop)``); scale, densify kernel and minimum depth may differ per
expert, because every stage projects afresh anyway.

Batched: a batch of B frames is padded once (points + valid mask) and moved to the device once
(:meth:`Cascade.prepare`); each stage is then one batched projection, one densify and one forward.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch
from torch import Tensor

from regnet_pl.data.datamodule import network_size, scale_intrinsics
from regnet_pl.data.files import load_yaml, sha256_file
from regnet_pl.data.frame import DataError, Frame
from regnet_pl.geometry import check_representation, check_rigid, se3_inverse
from regnet_pl.projection import MIN_POINTS_IN_VIEW, densify, points_in_view, project_inverse_depth
from regnet_pl.tracking import DEFAULT_TRACKING_URI, checkpoint_run_id, redact

__all__ = ["Cascade", "CascadeError", "CascadeResult", "Expert", "PhiPredictor", "PreparedBatch",
           "Preprocessing", "resolve_checkpoint"]

_MLFLOW_SCHEMES = ("runs:/", "models:/", "mlflow-artifacts:/")
_FILE_KEYS = {"name", "representation", "tracking_uri", "experts"}
_EXPERT_KEYS = {"name", "checkpoint", "preprocessing"}
_PREPROCESSING_KEYS = ("crop", "scale", "densify_kernel", "min_depth")


class CascadeError(ValueError):
    """A cascade file or its experts cannot be used; the message names the file and what is wrong."""


class PhiPredictor(Protocol):
    """What a stage needs from an expert model (``RegNet`` implements it)."""

    def predict_phi(self, image: Tensor, depth: Tensor) -> Tensor:
        """image B×3×H×W RGB [0, 1], depth B×1×H×W densified inverse depth (1/m) → φ̂ B×4×4 float64."""
        ...


def _whole(value: object) -> bool:
    """An int, or a float with no fraction (3.0 from a JSON writer); not a bool. float() of a 400-digit int
    would overflow."""
    if isinstance(value, float):
        return value.is_integer()
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class Preprocessing:
    """How an expert's inputs were made in training (the DataModule's settings).

    crop: (height, width) the source crops every frame to, None = the source's own size.
    scale: resize factor from the crop to the network input. densify_kernel: max-pool window (pixels at
    network size). min_depth: points closer to the camera are dropped (metres).
    """

    crop: tuple[int, int] | None
    scale: float
    densify_kernel: int
    min_depth: float

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], where: str, strict: bool = False) -> Preprocessing:
        """From the DataModule's hyperparameters (or, ``strict``: nothing else in it, a cascade file's
        ``preprocessing``); errors name ``where``."""
        missing = [k for k in ("scale", "densify_kernel", "min_depth") if k not in values]
        if missing:
            raise CascadeError(f"{where}: preprocessing lacks {', '.join(missing)}")
        unknown = sorted(set(values) - set(_PREPROCESSING_KEYS)) if strict else []
        if unknown:
            raise CascadeError(f"{where}: unknown key(s) {unknown}; expected {', '.join(_PREPROCESSING_KEYS)}")
        kernel = values["densify_kernel"]
        if not _whole(kernel):
            # int(3.7) would quietly run with 3
            raise CascadeError(f"{where}: densify_kernel must be an odd integer, got {kernel!r}")
        crop = values.get("crop")
        if crop is not None and (not isinstance(crop, Sequence) or isinstance(crop, str)
                                 or not all(_whole(v) for v in crop)):
            # int(370.6) would quietly crop to 370
            raise CascadeError(f"{where}: preprocessing crop must be [height, width] in whole pixels, got {crop!r}")
        try:
            crop = None if crop is None else (int(crop[0]), int(crop[1]))
            out = cls(crop, float(values["scale"]), int(values["densify_kernel"]), float(values["min_depth"]))
        except (TypeError, ValueError, OverflowError, IndexError) as err:
            raise CascadeError(f"{where}: bad preprocessing {dict(values)!r} ({err})") from None
        if crop is not None and (len(values["crop"]) != 2 or min(crop) < 1):
            raise CascadeError(f"{where}: preprocessing crop must be [height, width], got {values['crop']!r}")
        if not (0 < out.scale < math.inf and 0 < out.min_depth < math.inf and out.densify_kernel >= 1
                and out.densify_kernel % 2):
            raise CascadeError(f"{where}: bad preprocessing {dict(values)!r} (needs a finite scale > 0, a finite "
                               f"min_depth > 0 and an odd densify_kernel)")
        return out

    def network_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """Network input (height, width) for a cropped image of ``image_size`` (as the DataModule rounds)."""
        return network_size(image_size, self.scale)


@dataclass
class Expert:
    """One stage: a model predicting φ̂ and the preprocessing it was trained with.

    ``max_rotation_deg`` / ``max_translation_m`` / ``representation`` describe its training range
    (from the checkpoint; None for models that do not say). ``source`` names where it came from.
    """

    model: PhiPredictor
    preprocessing: Preprocessing
    name: str
    source: str = "<memory>"
    max_rotation_deg: float | None = None
    max_translation_m: float | None = None
    representation: str | None = None
    input_size: tuple[int, int] | None = None
    f: float | None = None  # the rotation's scale factor the expert was trained with
    # which weights ran: the checkpoint file's SHA-256 and the MLflow run of the fit that wrote it (None if unknown)
    sha256: str | None = None
    fit_run_id: str | None = None

    @classmethod
    def from_model(cls, model: Any, preprocessing: Preprocessing, name: str | None = None,
                   source: str = "<memory>") -> Expert:
        """Wrap a model (a ``RegNet`` or any :class:`PhiPredictor` with ``hparams``) for a stage."""
        hp = getattr(model, "hparams", None) or {}
        get = hp.get if isinstance(hp, Mapping) else lambda k, d=None: getattr(hp, k, d)
        size = get("input_size")
        rot, trans = get("max_rotation_deg"), get("max_translation_m")
        if name is None:
            name = f"{rot:g}deg_{trans:g}m" if rot is not None and trans is not None else type(model).__name__
        f = get("f")
        return cls(model, preprocessing, name, source,
                   None if rot is None else float(rot), None if trans is None else float(trans),
                   get("representation"), None if size is None else (int(size[0]), int(size[1])),
                   None if f is None else float(f))

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, name: str | None = None,
                        preprocessing: Preprocessing | None = None, source: str | None = None) -> Expert:
        """Load a Lightning checkpoint of :class:`~regnet_pl.models.regnet.RegNet` (eval mode, CPU).

        The preprocessing is read from the checkpoint's ``datamodule_hyper_parameters`` unless given.
        """
        from regnet_pl.models.regnet import RegNet  # the cascade itself needs only PhiPredictor

        path = os.fspath(path)
        source = source or path
        model = RegNet.load_expert(path)
        # mmap: reading the DataModule's few values does not load the weights a second time
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        dm = state.get("datamodule_hyper_parameters")
        stored = None
        if isinstance(dm, Mapping) and (preprocessing is None or all(k in dm for k in _PREPROCESSING_KEYS[1:])):
            stored = Preprocessing.from_mapping(dm, f"{source} (datamodule_hyper_parameters)")
        if preprocessing is None:
            if stored is None:
                raise CascadeError(
                    f"{source}: the checkpoint stores no DataModule hyperparameters (crop, scale, "
                    f"densify_kernel, min_depth); give them as 'preprocessing' for this expert in the "
                    f"cascade file"
                )
            preprocessing = stored
        elif stored is not None and stored != preprocessing:
            # the expert only knows the inputs it was trained on: another densify kernel or min_depth would
            # run without a word and give worse estimates
            raise CascadeError(f"{source}: the cascade file's preprocessing {preprocessing} differs from the one "
                               f"the checkpoint was trained with, {stored}; leave 'preprocessing' out")
        expert = cls.from_model(model, preprocessing, name, source)
        # hashed now: an MLflow URI's download is gone once the cascade is read
        expert.sha256, expert.fit_run_id = sha256_file(path), checkpoint_run_id(state)
        if expert.input_size is not None and preprocessing.crop is not None:
            expected = preprocessing.network_size(preprocessing.crop)
            if expected != expert.input_size:
                raise CascadeError(
                    f"{source}: model input_size {expert.input_size} does not match its preprocessing "
                    f"(crop {preprocessing.crop} × scale {preprocessing.scale} = {expected})"
                )
        return expert

    def describe(self) -> dict[str, Any]:
        """Plain values for reports (JSON, MLflow params)."""
        p = self.preprocessing
        return {"name": self.name, "source": self.source, "representation": self.representation, "f": self.f,
                "max_rotation_deg": self.max_rotation_deg, "max_translation_m": self.max_translation_m,
                "input_size": list(self.input_size) if self.input_size else None,
                "crop": list(p.crop) if p.crop else None, "scale": p.scale,
                "densify_kernel": p.densify_kernel, "min_depth": p.min_depth, "sha256": self.sha256,
                "fit_run_id": self.fit_run_id}


@dataclass
class PreparedBatch:
    """A batch of frames on the cascade's device, reusable for any number of initial calibrations.

    points: B×N×C float32 (LiDAR frame, metres), zero-padded; valid: B×N bool, None when nothing is padded.
    images / K: per network scale, B×3×h×w RGB [0, 1] float32 and B×3×3 float64 intrinsics (pixels).
    image_size: (height, width) of the (cropped) frames.
    """

    points: Tensor
    valid: Tensor | None
    images: dict[float, Tensor]
    K: dict[float, Tensor]
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class CascadeResult:
    """Estimates of every stage, on the CPU, float64.

    T: (S+1)×B×4×4 ``T_cam_velo`` estimates; ``T[0]`` = H_init, ``T[k]`` after stage k.
    phi: S×B×4×4, each stage's own prediction φ̂ (``T[k] = T[k-1] · φ̂_k⁻¹``).
    seconds: S wall-clock seconds of each stage for the whole batch (projection, densify, forward, update).
    stage_names: S expert names.
    points_in_view: B counts of LiDAR points in the image under H_init (``min_depth`` of the first expert or
    farther), from :meth:`Cascade.run` / :meth:`Cascade.run_frames`; under :data:`MIN_POINTS_IN_VIEW` an estimate
    means nothing.
    """

    T: Tensor
    phi: Tensor
    seconds: list[float]
    stage_names: list[str]
    prepare_seconds: float = 0.0
    points_in_view: list[int] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def final(self) -> Tensor:
        """B×4×4: the cascade's estimate after its last stage."""
        return self.T[-1]

    def decalibration(self) -> Tensor:
        """(S+1)×B×4×4: the estimated decalibration after each stage, φ̂ = inverse(Ĥ) · H_init."""
        return se3_inverse(self.T) @ self.T[0]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _as_batch(x: Tensor | np.ndarray, batch: int, name: str, shape: tuple[int, int]) -> Tensor:
    t = torch.as_tensor(x, dtype=torch.float64)
    if t.shape == shape:
        t = t.expand(batch, *shape)
    if t.shape != (batch, *shape):
        raise ValueError(f"{name}: expected {shape[0]}×{shape[1]} or {batch}×{shape[0]}×{shape[1]}, "
                         f"got {tuple(t.shape)}")
    return t


def _rigid_batch(T_init: Tensor | np.ndarray, batch: int) -> Tensor:
    """A caller's T_init as B×4×4 float64, refused unless rigid to the tolerance the calibration loaders allow (a
    calib.yaml rotation rounded to 4 decimals passes): a NaN or non-rigid T_init gave a NaN or nonsense estimate."""
    return check_rigid(_as_batch(T_init, batch, "T_init", (4, 4)), "T_init", atol=1e-4)


class Cascade:
    """Experts applied in order, each re-projecting with the estimate of the one before (paper Sec. III-C).

    ``Cascade(experts, device=...)`` or :meth:`from_yaml`. All experts must share the crop (see the module
    docstring). ``run(images, points, K, T_init)`` → :class:`CascadeResult`.
    """

    def __init__(self, experts: Sequence[Expert], name: str = "cascade", device: str | torch.device = "cpu",
                 source: str = "<memory>") -> None:
        if not experts:
            raise CascadeError(f"{source}: a cascade needs at least one expert")
        for i, e in enumerate(experts):
            if not isinstance(e, Expert):
                raise CascadeError(f"{source}: stage {i + 1} is a {type(e).__name__}, not an Expert; wrap a model with "
                                   "Expert.from_model(model, preprocessing) or load one with Expert.from_checkpoint")
        first = experts[0]
        for e in experts[1:]:
            if e.preprocessing.crop != first.preprocessing.crop:
                raise CascadeError(
                    f"{source}: expert {e.name!r} ({e.source}) was trained on crop {e.preprocessing.crop} "
                    f"but the first expert {first.name!r} ({first.source}) on {first.preprocessing.crop}; "
                    f"a cascade takes one input, so all its experts must share the crop (height, width)"
                )
        ranges = [(e.max_rotation_deg, e.max_translation_m) for e in experts]
        for i in range(1, len(ranges)):
            prev, cur = ranges[i - 1], ranges[i]
            if None not in prev and None not in cur and (cur[0] > prev[0] or cur[1] > prev[1]):
                warnings.warn(f"{source}: expert {experts[i].name!r} has a larger range {cur} than the "
                              f"stage before it {prev}; experts usually go from large to small ranges",
                              stacklevel=2)
        # stages are keyed by name (results, plots, MLflow): two experts of one range, or one expert twice, get
        # their stage number
        counts = Counter(e.name for e in experts)
        self.experts = [replace(e, name=f"{e.name}_stage{k + 1}") if counts[e.name] > 1 else e
                        for k, e in enumerate(experts)]
        self.name = name
        self.source = source
        self.device = torch.device("cpu")
        self.to(device)

    # -------------------------------------------------------------------------------------- building

    @classmethod
    def from_yaml(cls, path: str | os.PathLike, device: str | torch.device = "cpu",
                  tracking_uri: str | None = None) -> Cascade:
        """Load a cascade file (format in the module docstring).

        ``tracking_uri`` resolves MLflow URIs of a file that names none (default sqlite:///mlflow.db).
        """
        path = Path(path)
        where = str(path)
        if path.is_dir():
            inside = sorted(p.name for p in path.glob("*.yaml") if p.name in ("offline.yaml", "online.yaml"))
            hint = f"; the cascade files in it: {', '.join(inside)}" if inside else ""
            raise CascadeError(f"{where}: is a folder, not a cascade file (a YAML naming the experts){hint}")
        if not path.is_file():
            raise CascadeError(f"{where}: cascade file not found")
        if path.suffix.lower() == ".ckpt":
            raise CascadeError(f"{where}: is a checkpoint, not a cascade file; a cascade file is a YAML naming the "
                               f"experts in stage order (`experts: [{path.name}]` runs this one alone)")
        if path.suffix.lower() in (".pt", ".pt2", ".pth", ".onnx"):  # e.g. what regnet export wrote
            raise CascadeError(f"{where}: is a torch or ONNX file, not a cascade file (a YAML naming the experts' "
                               "Lightning .ckpt checkpoints in stage order)")
        try:
            data = load_yaml(path)
        except DataError as err:
            raise CascadeError(str(err)) from None
        if not isinstance(data, Mapping) or "experts" not in data:
            raise CascadeError(f"{where}: a cascade file is a mapping with an 'experts' list")
        unknown = set(data) - _FILE_KEYS
        if unknown:
            raise CascadeError(f"{where}: unknown key(s) {sorted(unknown)}; expected some of "
                               f"{sorted(_FILE_KEYS)}")
        entries = data["experts"]
        if not isinstance(entries, list) or not entries:
            raise CascadeError(f"{where}: 'experts' must be a non-empty list of checkpoints")
        representation = data.get("representation")
        if representation is not None:
            try:
                check_representation(representation)
            except ValueError as err:
                raise CascadeError(f"{where}: representation: {err}") from None
        uri = data.get("tracking_uri") or tracking_uri or DEFAULT_TRACKING_URI
        # a symlinked cascade file names its checkpoints from where the file really is
        folder = Path(os.path.realpath(path)).parent if path.is_symlink() else path.parent
        experts, from_cwd = [], []
        for i, entry in enumerate(entries):
            spot = f"{where}: experts[{i}]"
            if isinstance(entry, str):
                entry = {"checkpoint": entry}
            if not isinstance(entry, Mapping) or "checkpoint" not in entry:
                raise CascadeError(f"{spot}: expected a checkpoint path/URI or a mapping with 'checkpoint'")
            unknown = set(entry) - _EXPERT_KEYS
            if unknown:
                raise CascadeError(f"{spot}: unknown key(s) {sorted(unknown)}; expected some of "
                                   f"{sorted(_EXPERT_KEYS)}")
            prep = entry.get("preprocessing")
            if prep is not None:
                if not isinstance(prep, Mapping):
                    raise CascadeError(f"{spot}: 'preprocessing' must be a mapping")
                prep = Preprocessing.from_mapping(prep, f"{spot} preprocessing", strict=True)
            ref = str(entry["checkpoint"])
            with (resolver := resolve_checkpoint(ref, uri, where, base=folder)) as local:
                source = ref if ref.startswith(_MLFLOW_SCHEMES) else str(local)
                if resolver.from_cwd:
                    from_cwd.append(ref)
                try:
                    expert = Expert.from_checkpoint(local, entry.get("name"), prep, source=source)
                except (FileNotFoundError, ValueError) as err:
                    if isinstance(err, CascadeError):
                        raise CascadeError(f"{where}: {err}") from None
                    raise CascadeError(f"{where}: expert {source}: {err}") from None
            if representation is not None and expert.representation != representation:
                raise CascadeError(
                    f"{where}: expert {source} was trained for representation {expert.representation!r}, "
                    f"but the cascade file says {representation!r}"
                )
            experts.append(expert)
        if from_cwd:
            fixed = [os.path.relpath(os.path.realpath(r), os.path.realpath(folder)) for r in from_cwd]
            warnings.warn(f"{where}: {len(from_cwd)} of {len(entries)} expert checkpoints were found from the "
                          f"working directory, not beside the cascade file, as earlier versions wrote them; "
                          f"relative paths are taken from the file's folder, {folder}, so write them "
                          f"from there: {', '.join(fixed)}", UserWarning, stacklevel=2)
        return cls(experts, name=str(data.get("name") or path.stem), device=device, source=where)

    def to(self, device: str | torch.device) -> Cascade:
        """Move every expert model to ``device`` (models without ``.to`` stay where they are)."""
        self.device = torch.device(device)
        for e in self.experts:
            if hasattr(e.model, "to"):
                e.model.to(self.device)
        return self

    def subset(self, indices: Sequence[int]) -> Cascade:
        """A cascade of some of these experts (same device), e.g. ``[k]`` to run expert k alone."""
        return Cascade([self.experts[i] for i in indices], self.name, self.device, self.source)

    @property
    def crop(self) -> tuple[int, int] | None:
        """(height, width) every frame must be cropped to (pass it to ``open_source``), None = uncropped."""
        return self.experts[0].preprocessing.crop

    def __len__(self) -> int:
        return len(self.experts)

    def input_files(self) -> list[Path]:
        """The local files this cascade was read from (its YAML and checkpoints), which outputs must not replace."""
        refs = [self.source, *(e.source for e in self.experts)]
        return [Path(r) for r in refs if r and Path(r).is_file()]

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "file": self.source, "crop": list(self.crop) if self.crop else None,
                "experts": [e.describe() for e in self.experts]}

    # --------------------------------------------------------------------------------------- running

    def prepare(self, images: Sequence[np.ndarray] | np.ndarray, points: Sequence[np.ndarray | Tensor],
                K: Tensor | np.ndarray) -> PreparedBatch:
        """Pad, resize and move a batch of frames once; the result serves any number of ``run_prepared``.

        images: B images H×W×3 uint8 RGB (or one B×H×W×3 array), already cropped to :attr:`crop`.
        points: B scans N_i×3 or N_i×4 (LiDAR frame, metres). K: 3×3 or B×3×3 intrinsics of the crop (pixels).
        """
        if isinstance(images, np.ndarray | Tensor) and images.ndim == 3:
            raise ValueError(f"prepare: images is one image {tuple(images.shape)}; pass a list of them ([image]) or "
                             "a B×H×W×3 array")
        batch = len(images)
        if batch == 0 or len(points) != batch:
            raise ValueError(f"prepare: need as many point clouds as images (>= 1), got {len(points)} "
                             f"and {batch}")
        images = [np.asarray(im) for im in images]
        for i, im in enumerate(images):
            # a float image in [0, 1] or a 16-bit one was divided by 255 like 8-bit data: a wrong estimate, no error
            if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
                raise ValueError(f"prepare: images[{i}] must be H×W×3 uint8 RGB, got {im.dtype} {tuple(im.shape)}")
        sizes = {tuple(int(s) for s in im.shape[:2]) for im in images}
        if len(sizes) != 1:
            raise ValueError(f"prepare: all images of a batch must have one size, got {sorted(sizes)}")
        size = sizes.pop()
        if self.crop is not None and size != self.crop:
            raise ValueError(f"prepare: images are {size[0]}×{size[1]} but the cascade's experts were "
                             f"trained on the crop {self.crop[0]}×{self.crop[1]}; open the source with "
                             f"crop=cascade.crop")
        for e in self.experts:
            if e.input_size is not None and e.preprocessing.network_size(size) != e.input_size:
                raise ValueError(f"prepare: images of {size[0]}×{size[1]} at scale {e.preprocessing.scale} "
                                 f"give {e.preprocessing.network_size(size)}, but expert {e.name!r} "
                                 f"({e.source}) takes {e.input_size}")
        K = _as_batch(K, batch, "K", (3, 3))
        clouds = [torch.as_tensor(p, dtype=torch.float32) for p in points]
        width = {int(p.shape[-1]) for p in clouds}
        if len(width) != 1 or width.pop() not in (3, 4) or any(p.ndim != 2 for p in clouds):
            raise ValueError("prepare: every point cloud must be N×3 or N×4 (the same for the whole batch)")
        empty = [i for i, p in enumerate(clouds) if len(p) == 0]
        if empty:
            raise ValueError(f"prepare: points[{empty[0]}] holds no point: no depth image, no estimate")
        n = max(int(p.shape[0]) for p in clouds)
        padded = torch.zeros(batch, n, clouds[0].shape[1], dtype=torch.float32)
        valid = torch.zeros(batch, n, dtype=torch.bool)
        for i, p in enumerate(clouds):
            padded[i, : p.shape[0]] = p
            valid[i, : p.shape[0]] = True
        scales = sorted({e.preprocessing.scale for e in self.experts})
        prepared = PreparedBatch(
            points=padded.to(self.device),
            valid=None if bool(valid.all()) else valid.to(self.device),
            images={s: self._image_tensor(images, s, size).to(self.device) for s in scales},
            K={s: torch.from_numpy(np.stack([scale_intrinsics(k.numpy(), s, size) for k in K])).to(self.device)
               for s in scales},
            image_size=size,
        )
        return prepared

    @staticmethod
    def _image_tensor(images: Sequence[np.ndarray], scale: float, size: tuple[int, int]) -> Tensor:
        # the DataModule's resize (FrameInputs.image_tensor): cv2 INTER_AREA, then [0, 1] floats
        h, w = round(size[0] * scale), round(size[1] * scale)
        out = np.stack([im if scale == 1.0 else cv2.resize(np.ascontiguousarray(im), (w, h),
                                                           interpolation=cv2.INTER_AREA) for im in images])
        return torch.from_numpy(out).permute(0, 3, 1, 2).float().div_(255.0)

    @torch.inference_mode()
    def run_prepared(self, batch: PreparedBatch, T_init: Tensor | np.ndarray) -> CascadeResult:
        """Every stage on a prepared batch, from initial calibrations T_init (4×4 or B×4×4, LiDAR→camera)."""
        B = len(batch)
        T = _as_batch(T_init, B, "T_init", (4, 4)).to(self.device)
        estimates, phis, seconds = [T], [], []
        for e in self.experts:
            p = e.preprocessing
            _sync(self.device)
            t0 = time.perf_counter()
            size = p.network_size(batch.image_size)
            sparse = project_inverse_depth(batch.points, batch.K[p.scale], T, size, min_depth=p.min_depth,
                                           valid=batch.valid)
            # in place: the sparse image is not needed again, and an image-sized allocation is saved
            depth = densify(sparse, p.densify_kernel, out=sparse).unsqueeze(1)
            phi = e.model.predict_phi(batch.images[p.scale], depth).to(self.device, torch.float64)
            if phi.shape != (B, 4, 4):
                raise ValueError(f"expert {e.name!r} ({e.source}) returned φ̂ of shape {tuple(phi.shape)}, "
                                 f"expected {(B, 4, 4)}")
            T = T @ se3_inverse(phi)  # paper Sec. III-C: Ĥ = H_init · φ̂⁻¹, iterated
            _sync(self.device)
            seconds.append(time.perf_counter() - t0)
            estimates.append(T)
            phis.append(phi)
        return CascadeResult(torch.stack(estimates).cpu(), torch.stack(phis).cpu(), seconds,
                             [e.name for e in self.experts])

    def run(self, images: Sequence[np.ndarray] | np.ndarray, points: Sequence[np.ndarray | Tensor],
            K: Tensor | np.ndarray, T_init: Tensor | np.ndarray, warn: bool = True) -> CascadeResult:
        """The cascade on a batch of frames (inputs as for :meth:`prepare`) from T_init (4×4 or B×4×4); ``warn``:
        warn of frames with too few points in view (``points_in_view`` of the result counts them either way)."""
        t0 = time.perf_counter()
        batch = self.prepare(images, points, K)
        prepare_seconds = time.perf_counter() - t0
        T = _rigid_batch(T_init, len(batch))
        counts = self._in_view(points, _as_batch(K, len(batch), "K", (3, 3)), T, [batch.image_size] * len(batch),
                               "Cascade.run", warn)
        result = self.run_prepared(batch, T)
        result.prepare_seconds, result.points_in_view = prepare_seconds, counts
        return result

    def _in_view(self, points: Sequence[np.ndarray | Tensor], K: Sequence, T: Tensor,
                 sizes: Sequence[tuple[int, int]], caller: str, warn: bool) -> list[int]:
        """Each frame's LiDAR points in the image under T; ``warn``: say which frames have too few."""
        min_depth = self.experts[0].preprocessing.min_depth
        counts = [points_in_view(torch.as_tensor(p)[:, :3], k, t, size, min_depth)
                  for p, k, t, size in zip(points, K, T, sizes, strict=True)]
        blind = [i for i, n in enumerate(counts) if n < MIN_POINTS_IN_VIEW]
        if blind and warn:
            # the network still answers, from an empty depth image: a T in mm, an inverse or an identity T
            warnings.warn(f"{caller}: frame(s) {blind[:5]} have fewer than {MIN_POINTS_IN_VIEW} LiDAR points in "
                          "the image under T_init (is it LiDAR → camera, in metres?); their estimates mean nothing",
                          stacklevel=3)
        return counts

    def prepare_frames(self, frames: Sequence[Frame]) -> PreparedBatch:
        """:meth:`prepare` for :class:`~regnet_pl.data.frame.Frame` objects (cropped to :attr:`crop`)."""
        return self.prepare([f.image for f in frames], [f.points for f in frames],
                            np.stack([f.K for f in frames]))

    def run_frames(self, frames: Sequence[Frame], T_init: Tensor | np.ndarray | None = None,
                   warn: bool = True) -> CascadeResult:
        """The cascade on frames; T_init defaults to each frame's ``T_cam_velo`` (the rig's calibration); ``warn``
        as for :meth:`run`."""
        if not frames:
            raise ValueError("run_frames: no frames")
        if T_init is None:  # the sources' own, checked when they were opened
            T_init = torch.from_numpy(np.stack([f.T_cam_velo for f in frames]))
        else:
            T_init = _rigid_batch(T_init, len(frames))
        counts = self._in_view([f.points for f in frames], [f.K for f in frames], T_init,
                               [f.image_size for f in frames], "Cascade.run_frames", warn)
        result = self.run_prepared(self.prepare_frames(frames), T_init)
        result.points_in_view = counts
        return result


class resolve_checkpoint:
    """Context manager: a local checkpoint file for a path or an MLflow URI (downloaded to a temp folder).

    Relative paths are taken from ``base`` (the cascade file's folder; None: the working directory), or
    from the working directory when only that holds them (files of earlier versions; ``from_cwd`` says so).
    URIs (``runs:/<run>/<path>``, ``models:/<name>/<ver>``, ``mlflow-artifacts:/…``) are downloaded with
    ``mlflow.artifacts.download_artifacts`` from ``tracking_uri``; a download that is a folder (an MLflow
    model) must hold exactly one ``*.ckpt``.
    """

    def __init__(self, ref: str, tracking_uri: str, where: str, base: Path | None = None) -> None:
        self.ref, self.tracking_uri, self.where, self.base = ref, tracking_uri, where, base
        self.from_cwd = False  # found from the working directory only (a file of an earlier version)
        self._tmp: tempfile.TemporaryDirectory | None = None

    def _local(self) -> Path:
        path = Path(self.ref).expanduser()
        folder = path if path.is_absolute() or self.base is None else self.base / path
        if folder.is_dir():  # "not found" of a folder that is there read as a typo
            found = sorted(p.name for p in folder.glob("*.ckpt"))
            raise CascadeError(f"{self.where}: {self.ref} is a folder, not a checkpoint file"
                               + (f"; it holds {', '.join(found[:3])}" if found else ""))
        if path.is_absolute() or self.base is None:
            if not path.is_file():
                raise CascadeError(f"{self.where}: expert checkpoint not found: {path}")
            return path
        beside = self.base / path
        if beside.is_file():
            # the short form for reports, unless a symlinked folder before a '..' makes it another file
            short = Path(os.path.normpath(beside))
            return short if short.is_file() and os.path.samefile(short, beside) else beside
        if path.is_file():
            self.from_cwd = True
            return path
        tried = os.path.abspath(beside)
        also = "" if os.path.abspath(path) == tried else \
            f", nor from the working directory {Path.cwd()}, as earlier versions took them"
        # conf/cascade/*.yaml name what `make experts` writes: a fresh checkout has none of it yet
        untrained = "; `make experts` trains them (after `make demo`: runs/demo/offline.yaml, online.yaml)" \
            if "runs/experts/" in Path(tried).as_posix() else ""
        raise CascadeError(f"{self.where}: expert checkpoint not found: {self.ref} (relative paths are taken from "
                           f"the cascade file's folder: not at {tried}{also}){untrained}")

    def __enter__(self) -> Path:
        if not self.ref.startswith(_MLFLOW_SCHEMES):
            return self._local()
        import mlflow.artifacts
        from mlflow.exceptions import MlflowException

        store = self.tracking_uri.removeprefix("sqlite:///") if self.tracking_uri.startswith("sqlite:///") else None
        if store is not None and not Path(store).is_file():
            # MLflow would create an empty store there just to find the run missing from it
            raise CascadeError(f"{self.where}: cannot fetch expert {self.ref}: there is no MLflow store at "
                               f"{redact(self.tracking_uri)} (give the tracking URI that holds the run)")
        self._tmp = tempfile.TemporaryDirectory(prefix="regnet-cascade-")
        try:
            local = Path(mlflow.artifacts.download_artifacts(artifact_uri=self.ref, dst_path=self._tmp.name,
                                                             tracking_uri=self.tracking_uri))
        except (MlflowException, OSError) as err:
            self.__exit__()
            raise CascadeError(f"{self.where}: cannot fetch expert {self.ref} from MLflow at "
                               f"{redact(self.tracking_uri)} ({err})") from None
        if local.is_dir():
            found = sorted(local.rglob("*.ckpt"))
            if len(found) != 1:
                self.__exit__()
                raise CascadeError(f"{self.where}: {self.ref} holds {len(found)} .ckpt files, expected "
                                   f"exactly one")
            local = found[0]
        return local

    def __exit__(self, *exc: object) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
