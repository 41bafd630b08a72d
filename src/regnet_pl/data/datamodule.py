"""LightningDataModule: frames → random decalibration → inverse-depth projection → network inputs.

Training draws a fresh φ for every sample every epoch (unlimited data from one calibrated rig, paper
Sec. III-A). Validation and test use fixed φ — from a seed or a perturbation CSV — so every run evaluates
on exactly the same decalibrations. Frame ``i`` of the validation set uses row ``i mod n`` of the CSV.
"""

from __future__ import annotations

import glob
import itertools
import math
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
from lightning.pytorch.utilities import rank_zero_info
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from regnet_pl.data.decalibration import (
    fixed_decalibrations,
    read_perturbations,
    sample_decalibration,
    write_perturbations,
)
from regnet_pl.data.files import check_point_file_sizes, path_str
from regnet_pl.data.frame import DataError, Frame, FrameSource, swap_partner
from regnet_pl.data.photometric import PhotometricJitter
from regnet_pl.data.rig import ground_truth_warnings, open_source, recordings_in
from regnet_pl.data.splits import load_split_folders
from regnet_pl.geometry import check_ranges, check_representation, encode, se3_to_params
from regnet_pl.projection import densify, project_inverse_depth


def network_size(image_size: tuple[int, int], scale: float) -> tuple[int, int]:
    """(height, width) in pixels of an image of ``image_size`` resized by ``scale``, each rounded."""
    h, w = image_size
    return round(h * scale), round(w * scale)


def scale_intrinsics(K: np.ndarray, scale: float, image_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an ``image_size`` (height, width) image after its resize by ``scale`` to
    :func:`network_size` (pixel centres at integer coordinates).

    Each axis scales by its own ratio of the rounded size: 370 rows at 0.25 become 92, a factor of 0.2486,
    which cv2.resize applies; K scaled by 0.25 put the depth image's bottom rows half a pixel off the image.
    """
    h, w = image_size
    nh, nw = network_size(image_size, scale)
    sx, sy = nw / w, nh / h
    K = np.diag([sx, sy, 1.0]) @ K
    # a pixel centre c maps to (c + 0.5)·s − 0.5
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    return K


class FrameInputs:
    """Turns a :class:`Frame` and a decalibration φ into one network sample (all in network resolution)."""

    def __init__(self, scale: float, densify_kernel: int, min_depth: float, representation: str,
                 max_rotation_deg: float, max_translation_m: float, f: float) -> None:
        self.scale = scale
        self.densify_kernel = densify_kernel
        self.min_depth = min_depth
        self.encode_args = (representation, max_rotation_deg, max_translation_m, f)

    def network_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        return network_size(image_size, self.scale)

    def image_tensor(self, frame: Frame) -> torch.Tensor:
        img = frame.image
        if self.scale != 1.0:
            h, w = self.network_size(frame.image_size)
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)

    def __call__(self, frame: Frame, phi: torch.Tensor, image: torch.Tensor | None = None) -> dict[str, Any]:
        """One sample; ``image`` is :meth:`image_tensor` of the frame when the caller already has it."""
        K = torch.from_numpy(scale_intrinsics(frame.K, self.scale, frame.image_size))
        T_gt = torch.from_numpy(frame.T_cam_velo).to(torch.float64)
        T_init = T_gt @ phi
        size = self.network_size(frame.image_size)
        points = torch.from_numpy(frame.points[:, :3])
        depth = project_inverse_depth(points, K, T_init, size, min_depth=self.min_depth)
        depth = densify(depth, self.densify_kernel, out=depth)
        return {
            "image": self.image_tensor(frame) if image is None else image,
            "depth": depth.unsqueeze(0).float(),
            "target": encode(phi, *self.encode_args).float(),
            "phi": phi,
            "T_init": T_init,
            "T_gt": T_gt,
            "K": K,
            "frame_id": frame.frame_id,
        }


class _Frames(Dataset):
    """Concatenation of frame sources, with an optional in-memory cache of decoded frames.

    The cache also keeps each frame's image at network resolution, so a cached sample costs only the
    projection (the resize is as expensive as the projection itself).
    """

    def __init__(self, sources: Sequence[FrameSource], inputs: FrameInputs, cache: bool) -> None:
        self.sources = list(sources)
        self.inputs = inputs
        self.offsets = np.cumsum([0] + [len(s) for s in self.sources])
        self.cache: dict[int, tuple[Frame, torch.Tensor]] | None = {} if cache else None

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def frame(self, index: int) -> Frame:
        return self._frame_and_image(index)[0]

    def _frame_and_image(self, index: int) -> tuple[Frame, torch.Tensor | None]:
        if self.cache is not None and index in self.cache:
            return self.cache[index]
        s = int(np.searchsorted(self.offsets, index, side="right") - 1)
        frame = self.sources[s][index - int(self.offsets[s])]
        if self.cache is None:
            return frame, None
        self.cache[index] = (frame, self.inputs.image_tensor(frame))
        return self.cache[index]

    def sample(self, index: int, phi: torch.Tensor) -> dict[str, Any]:
        frame, image = self._frame_and_image(index)
        return self.inputs(frame, phi, image)


# Offset of the jitter's seed from φ's, so that the two streams differ. torch's CPU generator keeps a seed's low
# 32 bits, so the jitter stream of seed s is the φ stream of seed s + 0x7F4A7C15: distinct, not independent in
# any stronger sense (nothing needs more).
_JITTER_STREAM = 0x9E3779B97F4A7C15


class TrainingSamples(_Frames):
    """Every access draws a new φ (uniform in the expert's range) for the frame, and with ``photometric``
    a new photometric jitter of its camera image (:class:`~regnet_pl.data.photometric.PhotometricJitter`).

    ``dataset[i]`` draws from the running generators; ``dataset[(i, seed)]`` (what :class:`DrawSampler`
    yields) reseeds them first, so that draw depends on the seed alone, not on the process or worker. The
    jitter has a generator of its own, so φ's stream is the same whatever the jitter's strength: runs that
    differ only in ``photometric`` see the same decalibrations.
    """

    def __init__(self, sources: Sequence[FrameSource], inputs: FrameInputs, max_rotation_deg: float,
                 max_translation_m: float, seed: int, cache: bool = False, photometric: float = 0.0) -> None:
        super().__init__(sources, inputs, cache)
        self.range = (max_rotation_deg, max_translation_m)
        self.jitter = PhotometricJitter(photometric)
        self.generator = torch.Generator()
        self.jitter_generator = torch.Generator()
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(seed)
        self.jitter_generator.manual_seed((seed + _JITTER_STREAM) % 2**63)

    def draw(self, index: int, jitter: bool = True) -> dict[str, Any]:
        """A sample of frame ``index`` with a new φ; ``jitter=False`` keeps the camera image as recorded."""
        sample = self.sample(index, sample_decalibration(1, *self.range, generator=self.generator)[0])
        if jitter and self.jitter:
            sample["image"] = self.jitter(sample["image"], self.jitter_generator)
        return sample

    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, Any]:
        if isinstance(item, tuple):
            item, seed = item
            self.reseed(seed)
        return self.draw(item)


def draw_seed(seed: int, epoch: int, index: int) -> int:
    """The seed of frame ``index``'s draw (φ and jitter) in ``epoch`` of a run seeded with ``seed``."""
    return int(np.random.SeedSequence([seed, epoch, index]).generate_state(1, np.uint64)[0]) % 2**63


class DrawSampler(DistributedSampler):
    """The training order, each frame index paired with the seed of its draw: ``(index, draw_seed)``.

    This rank's share of one permutation of the frames per epoch (``DistributedSampler``, shuffled with
    ``seed + epoch``; one rank: all of it). The draw's seed is a function of (seed, epoch, index), so every
    frame of an epoch gets its own φ on whichever rank and worker loads it, and a run draws the same whatever
    the number of ranks and workers.

    ``resume``: (epoch, samples of this rank's share trained on) from a checkpoint; when the next iteration is
    of that epoch, it starts after them.
    """

    def __init__(self, dataset: Dataset, seed: int, num_replicas: int = 1, rank: int = 0) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed)
        self.resume: tuple[int, int] | None = None

    def __iter__(self):
        (epoch, trained), self.resume = self.resume or (None, 0), None
        for index in itertools.islice(super().__iter__(), trained if epoch == self.epoch else 0, None):
            yield index, draw_seed(self.seed, self.epoch, index)


class _Deferred:
    """An iterator made by ``make`` at its first ``next``."""

    def __init__(self, make: Callable[[], Iterator]) -> None:
        self.make, self.iterator = make, None

    def __iter__(self) -> _Deferred:
        return self

    def __next__(self) -> Any:
        if self.iterator is None:
            self.iterator = self.make()
        return next(self.iterator)


class TrainingLoader(DataLoader):
    """The training DataLoader, resumable mid-epoch through Lightning's ``state_dict`` / ``load_state_dict``.

    Training is by steps and ``last.ckpt`` is written at every validation, so a resume nearly always starts
    inside an epoch; without a loader state it replayed the epoch's first batches. The checkpoint holds the
    epoch and how many of its batches this rank trained on (``trained_batches()``, Lightning's batch
    progress), and the resumed run trains on the rest, each frame with the φ the uninterrupted run drew.
    Lightning makes the resumed epoch's iterator before it sets the sampler's epoch (for the epoch it then
    trains, which is the next one when the checkpoint followed an epoch's last batch); workers would take
    their first indices at once, from the wrong epoch, so the iterator starts at the first batch.

    On another number of ranks or batch size Lightning's restored batch count means other frames (skipping by
    it lost some, and unequal shares hung DDP), so the rest of the resumed epoch repeats its first batches, with
    a warning, as it does from a checkpoint without this state.
    """

    def __init__(self, dataset: Dataset, sampler: DrawSampler, trained_batches: Callable[[], int],
                 **kwargs: Any) -> None:
        super().__init__(dataset, sampler=sampler, **kwargs)
        self.trained_batches = trained_batches
        self.restored = False

    def __iter__(self) -> Iterator:
        return _Deferred(self._start)

    def _start(self) -> Iterator:
        done = self.trained_batches()  # at an epoch's first batch: 0 unless Lightning resumed inside it
        if done and not self.restored:
            warnings.warn(f"resumed inside epoch {self.sampler.epoch} after {done} batches, from a checkpoint without "
                          "the training loader's state (written before regnet-pl saved it, or on another number "
                          "of ranks or batch size): the rest of this epoch repeats its first batches", stacklevel=2)
        self.restored = False
        return DataLoader.__iter__(self)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.sampler.epoch, "batches": self.trained_batches(), "batch_size": self.batch_size,
                "ranks": self.sampler.num_replicas}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if (state.get("batch_size"), state.get("ranks")) != (self.batch_size, self.sampler.num_replicas):
            return
        self.sampler.resume = (int(state["epoch"]), int(state["batches"]) * self.batch_size)
        self.restored = True


class FixedSamples(_Frames):
    """Frame ``i`` is decalibrated by ``phis[i % len(phis)]`` — the same on every run.

    swap_images: each sample also holds ``image_swapped``, the camera image (network size) of another frame
    of its sequence (:func:`~regnet_pl.data.frame.swap_partner`), for the camera-dependence check.
    """

    def __init__(self, sources: Sequence[FrameSource], inputs: FrameInputs, phis: torch.Tensor,
                 cache: bool = False, swap_images: bool = False) -> None:
        super().__init__(sources, inputs, cache)
        self.phis = phis
        if swap_images:
            short = [s.name for s in self.sources if len(s) < 2]
            if short:
                raise DataError(f"{', '.join(short)}: swapping camera images (data.val_swap_images) needs at "
                                f"least 2 frames per sequence")
        self.swap_images = swap_images

    def __getitem__(self, index: int) -> dict[str, Any]:
        sample = self.sample(index, self.phis[index % len(self.phis)])
        if self.swap_images:
            s = int(np.searchsorted(self.offsets, index, side="right") - 1)
            start, n = int(self.offsets[s]), len(self.sources[s])
            partner, image = self._frame_and_image(start + swap_partner(index - start, n))
            sample["image_swapped"] = self.inputs.image_tensor(partner) if image is None else image
        return sample


class CalibratedSamples(_Frames):
    """Frame ``i`` with its true calibration (φ = identity): the camera image and the inverse-depth image
    the LiDAR gives under ``T_cam_velo``, the target of :mod:`regnet_pl.pretext`."""

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.sample(index, torch.eye(4, dtype=torch.float64))


def resolve_drives(root: str | os.PathLike, entries: Sequence[str], key: str = "data") -> list[Path]:
    """Entries are folders (drive, sequence or own-rig) relative to ``root``; glob patterns allowed. Missing
    folders are one DataError naming them all (``key``: the option that lists them) and what ``root`` holds."""
    root = Path(root)
    out: list[Path] = []
    for entry in entries:
        pattern = str(root / entry)
        matches = sorted(glob.glob(pattern)) if glob.has_magic(pattern) else [pattern]
        if not matches:
            raise DataError(f"{pattern}: no folder matches this data entry")
        out += [Path(m) for m in matches]
    # a glob and a folder it matches, or one folder twice: its frames would count twice in every mean
    unique = {os.path.realpath(p): p for p in reversed(out)}
    if len(unique) < len(out):
        twice = sorted({str(p) for p in out if unique[os.path.realpath(p)] is not p})
        warnings.warn(f"{key}: {', '.join(twice)} listed more than once; each folder is read once", stacklevel=2)
        out = [p for p in out if unique[os.path.realpath(p)] is p]
    missing = [p for p in out if not p.exists()]
    if not missing:
        return out
    if not root.is_dir():
        raise DataError(f"{root}: missing folder (the root of the {key} folders)")
    held = recordings_in(root)
    if root == Path("."):  # paths given on the command line
        holds = ""
    elif held:
        holds = f"; {root} holds {', '.join(held[:5])}{', …' * (len(held) > 5)}"
    else:
        holds = f"; {root} holds no recording folders"
    if len(missing) == 1:
        raise DataError(f"{missing[0]}: missing folder ({key}){holds}")
    names = [os.path.relpath(p, root) for p in missing]
    more = f" and {len(names) - 5} more" if len(names) > 5 else ""
    count = f"all {len(out)}" if len(missing) == len(out) else f"{len(missing)} of the {len(out)}"
    where = "" if root == Path(".") else f"{root}: "
    raise DataError(f"{where}{count} {key} folders are missing: {', '.join(names[:5])}{more}{holds}")


PERTURBATION_PLACEHOLDERS = ("root", "max_rotation_deg", "max_translation_m")


def _check_placeholders(key: str, path: str | None) -> None:
    """A perturbation path may name the expert's range only by :data:`PERTURBATION_PLACEHOLDERS`."""
    if not path:
        return
    try:
        path.format(**dict.fromkeys(PERTURBATION_PLACEHOLDERS, "0"))
    except (KeyError, IndexError, ValueError) as err:
        allowed = ", ".join(f"{{{p}}}" for p in PERTURBATION_PLACEHOLDERS)
        raise ValueError(f"{key}: {path!r} has a placeholder other than {allowed} ({type(err).__name__}: "
                         f"{err}); double a brace, {{{{ or }}}}, for a literal one") from None


class CalibrationDataModule(L.LightningDataModule):
    """RegNet training data from any frame source (synthetic and KITTI raw by default, odometry, own rig).

    Args:
        root: folder the ``train``/``val``/``test`` entries are relative to.
        train, val, test: drive / sequence / own-rig folders (glob patterns allowed).
        split: a split file (``conf/splits/*.yaml``, KITTI raw date/drive lists) that fills any of
            ``train``/``val``/``test`` left empty.
        crop: (height, width) every image is cropped to (K adjusted); ``None`` keeps the source's size.
        scale: resize factor from the crop to the network input (K scaled, points projected at that size).
        densify_kernel: max-pool window (pixels at network size) that upsamples the sparse depth image.
        min_depth: points closer to the camera than this (metres) are dropped.
        representation, f, max_rotation_deg, max_translation_m: the expert's target encoding and range
            (linked from the model's arguments by the CLI, so they are given once).
        val_perturbations, test_perturbations: perturbation CSVs; when the file is missing it is written
            from ``seed`` so later runs reuse exactly the same draws. ``{max_rotation_deg}`` and
            ``{max_translation_m}`` in the path are replaced by the expert's range, so one config serves
            all five experts, and ``{root}`` by ``root``, so the draws stay with their data set.
        normalization_samples: training samples used for the input mean statistics (camera images as
            recorded, without the photometric jitter: at inference they are not jittered either).
        photometric: strength of the photometric jitter of training images (0 = off, 1 = contrast
            ×[1/2.5, 2.5], brightness ±0.15, gamma, saturation, white balance, blur and noise; at most 2;
            :mod:`regnet_pl.data.photometric`). Validation and test images are never jittered.
        cache_frames: keep decoded frames in memory (small data sets; saves PNG decoding per sample).
        val_swap_images: validation batches also carry ``image_swapped``, another frame's camera image, and
            the model logs its errors with it (``val_swapped/*``, ``val/camera_ratio_*``: whether the
            network uses the camera at all; one more image read and forward pass per validation sample).
    """

    def __init__(
        self,
        root: str = "data/synthetic",
        train: list[str] | str | None = None,
        val: list[str] | str | None = None,
        test: list[str] | str | None = None,
        split: str | None = None,
        crop: tuple[int, int] | None = None,
        scale: float = 1.0,
        densify_kernel: int = 5,
        min_depth: float = 1.0,
        representation: str = "dual_quaternion",
        f: float = 100.0,
        max_rotation_deg: float = 20.0,
        max_translation_m: float = 1.5,
        batch_size: int = 1,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = False,
        seed: int = 0,
        val_perturbations: str | None = None,
        test_perturbations: str | None = None,
        normalization_samples: int = 64,
        cache_frames: bool = False,
        val_swap_images: bool = False,
        photometric: float = 0.0,
    ) -> None:
        super().__init__()
        check_representation(representation)
        check_ranges(max_rotation_deg, max_translation_m, f)
        if not 0 < scale <= 4:
            raise ValueError(f"data.scale must be in (0, 4], got {scale!r}")
        if densify_kernel < 1 or densify_kernel % 2 == 0:
            raise ValueError(f"data.densify_kernel must be a positive odd number, got {densify_kernel!r}")
        if batch_size < 1:
            raise ValueError(f"data.batch_size must be >= 1, got {batch_size!r}")
        if num_workers < 0:
            raise ValueError(f"data.num_workers must be >= 0, got {num_workers!r}")
        if min_depth <= 0:
            raise ValueError(f"data.min_depth must be > 0, got {min_depth!r}")
        if crop is not None and (len(crop) != 2 or min(crop) < 1):
            raise ValueError(f"data.crop must be [height, width] of positive ints, got {crop!r}")
        if normalization_samples < 1:
            raise ValueError(f"data.normalization_samples must be >= 1, got {normalization_samples!r}")
        if not 0 <= seed < 2**63:
            # numpy's SeedSequence refuses a negative seed only after the frames are loaded, naming no key
            raise ValueError(f"data.seed must be in [0, 2**63), got {seed!r}")
        PhotometricJitter(photometric)  # refuses a strength out of range before anything is loaded
        # paths as str before save_hyperparameters reads these arguments: a PosixPath in the hyperparameters left a
        # checkpoint that no weights-only load (the cascade's, regnet evaluate's) reads
        root, split, val_perturbations, test_perturbations = (
            path_str(v) for v in (root, split, val_perturbations, test_perturbations))
        train, val, test = (path_str(v) if v is None or isinstance(v, str | os.PathLike) else [path_str(f) for f in v]
                            for v in (train, val, test))
        _check_placeholders("data.val_perturbations", val_perturbations)
        _check_placeholders("data.test_perturbations", test_perturbations)
        self.save_hyperparameters()
        self.root = root
        # one folder given as a str was read as its characters ("15 of the 16 data.train folders are missing: 2, 0")
        self.entries = {k: [v] if isinstance(v, str) else list(v or [])
                        for k, v in (("train", train), ("val", val), ("test", test))}
        if split is not None:
            for name, folders in load_split_folders(split).items():
                self.entries[name] = self.entries[name] or folders
        self.crop = tuple(crop) if crop is not None else None
        self.inputs = FrameInputs(scale, densify_kernel, min_depth, representation, max_rotation_deg,
                                  max_translation_m, f)
        self.range = (max_rotation_deg, max_translation_m)
        self.loader_args = {"batch_size": batch_size, "num_workers": num_workers, "pin_memory": pin_memory,
                            "persistent_workers": persistent_workers and num_workers > 0}
        self.seed = seed
        self.perturbation_files = {"val": val_perturbations, "test": test_perturbations}
        self.normalization_samples = normalization_samples
        self.cache_frames = cache_frames
        self._warned_calibrations: set[Path] = set()  # the drives of a KITTI date share a calibration file
        self.val_swap_images = val_swap_images
        self.photometric = photometric
        self.normalization: dict[str, list[float]] | None = None
        self.datasets: dict[str, Dataset] = {}
        self._sources: dict[str, list[FrameSource]] = {}
        self._sizes: dict[tuple[int, int], Path] = {}  # image size → the first folder of it (without a crop)

    # -- sources ----------------------------------------------------------------------------------------
    def sources(self, split: str) -> list[FrameSource]:
        """The opened frame sources of a split (calibration parsed once, here)."""
        if split not in self._sources:
            if not self.entries[split]:
                raise ValueError(f"data.{split} is empty: list the {split} drives (folders relative to data.root)")
            folders = resolve_drives(self.root, self.entries[split], f"data.{split}")
            opened = [open_source(p, crop=self.crop) for p in folders]
            for folder, source in zip(folders, opened, strict=True):
                check_point_file_sizes(source.point_files)
                source.check_image_sizes()  # an image of another size stopped training in its epoch
                # training learns T_cam_velo as the truth: one in cm (~100 points in view per frame) or inverted
                # as it is
                for warning in ground_truth_warnings(source, folder, self._warned_calibrations):
                    warnings.warn(warning, stacklevel=2)
            if self.crop is None:
                self._check_one_size(list(zip(folders, opened, strict=True)))
            self._sources[split] = opened
        return self._sources[split]

    def _check_one_size(self, new: list[tuple[Path, FrameSource]]) -> None:
        """Without data.crop every image keeps its size, and a batch (and the network) takes one size only."""
        for folder, source in new:
            self._sizes.setdefault(tuple(source.image_size), folder)
        if len(self._sizes) > 1:
            (a, a_folder), (b, b_folder) = list(self._sizes.items())[:2]
            smallest = (min(h for h, _ in self._sizes), min(w for _, w in self._sizes))
            raise DataError(f"data.crop is not set, so the images keep their sizes, but {a_folder} has {a[0]}x{a[1]} "
                            f"and {b_folder} {b[0]}x{b[1]} (height x width): set data.crop to one size they all "
                            f"hold, e.g. [{smallest[0]}, {smallest[1]}]")

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the network input."""
        size = self.crop if self.crop is not None else self.sources(self._first_split())[0].image_size
        return self.inputs.network_size(tuple(size))

    def _first_split(self) -> str:
        return next((s for s in ("train", "val", "test") if self.entries[s]), "train")

    # -- fixed perturbations ------------------------------------------------------------------------------
    def perturbation_file(self, split: str) -> Path | None:
        """The split's CSV path, with ``{root}``, ``{max_rotation_deg}`` and ``{max_translation_m}`` filled in."""
        path = self.perturbation_files.get(split)
        if not path:
            return None
        rot, trans = self.range
        return Path(path.format(root=self.root, max_rotation_deg=f"{rot:g}", max_translation_m=f"{trans:g}"))

    def perturbations(self, split: str, n: int) -> torch.Tensor:
        """φ for the validation/test split: from its CSV, or drawn from the seed (and written to the CSV).

        A CSV whose draws exceed the expert's range is refused: validating a 2° expert on 20° draws
        would silently report meaningless numbers.
        """
        path = self.perturbation_file(split)
        if path is not None and path.is_file():
            phis = read_perturbations(path)
            params = se3_to_params(phis)
            rot, trans = self.range
            if params[:, :3].abs().max() > math.radians(rot) + 1e-9 or params[:, 3:].abs().max() > trans + 1e-9:
                raise DataError(
                    f"{path}: perturbations exceed the expert's range ±{rot:g}° / ±{trans:g} m; use a CSV "
                    f"drawn for this range (e.g. put {{max_rotation_deg}} and {{max_translation_m}} in "
                    f"data.{split}_perturbations)"
                )
            widest = (math.degrees(float(params[:, :3].abs().max())), float(params[:, 3:].abs().max()))
            if widest[0] < rot / 2 and widest[1] < trans / 2:
                # a CSV drawn for a smaller expert: accepted, but its validation measures a smaller problem
                warnings.warn(f"{path}: its perturbations reach ±{widest[0]:.3g}° / ±{widest[1]:.3g} m, under half "
                              f"the expert's range ±{rot:g}° / ±{trans:g} m: data.{split}_perturbations was drawn for "
                              "a smaller expert?", stacklevel=2)
            if len(phis) < n:
                # frame i takes draw i: fewer draws were cycled, so another data set's file went unnoticed
                raise DataError(
                    f"{path}: {len(phis)} perturbations for the {n} {split} frames; it was drawn for another data "
                    f"set (put {{root}} in data.{split}_perturbations) or fewer frames: delete it to draw "
                    f"{n} from data.seed"
                )
            return phis
        seed = self.seed + {"val": 1, "test": 2}[split]
        phis = fixed_decalibrations(n, *self.range, seed=seed)
        if path:
            write_perturbations(path, phis)
            # a misspelt path would otherwise validate on new draws without a word
            rank_zero_info(f"{path}: written, {n} {split} perturbations drawn from data.seed + "
                           f"{seed - self.seed} for ±{self.range[0]:g}° / ±{self.range[1]:g} m (later fits reuse it)")
        return phis

    # -- Lightning hooks --------------------------------------------------------------------------------
    def _warn_on_shared_drives(self) -> None:
        train = {p.resolve() for p in resolve_drives(self.root, self.entries["train"], "data.train")}
        for split in ("val", "test"):
            shared = sorted(str(p) for p in resolve_drives(self.root, self.entries[split], f"data.{split}")
                            if p.resolve() in train)
            if shared:
                # an error in split files (a leak); here it may be meant, e.g. to check that a model can overfit
                warnings.warn(f"data.{split} shares {len(shared)} drive(s) with data.train ({', '.join(shared[:3])}"
                              f"{', ...' if len(shared) > 3 else ''}): its errors measure memorisation, not "
                              "calibration of unseen data", stacklevel=2)

    def setup(self, stage: str | None = None) -> None:
        if stage in ("fit", None) and "train" not in self.datasets:
            self._warn_on_shared_drives()
            self.datasets["train"] = TrainingSamples(self.sources("train"), self.inputs, *self.range,
                                                     seed=self.seed, cache=self.cache_frames,
                                                     photometric=self.photometric)
            self.normalization = self.compute_normalization()
        splits = {"fit": ["val"], "validate": ["val"], "test": ["test"], "predict": ["test"],
                  None: ["val", "test"]}[stage]
        for split in splits:
            if split not in self.datasets and self.entries[split]:
                n = sum(len(s) for s in self.sources(split))
                self.datasets[split] = FixedSamples(self.sources(split), self.inputs,
                                                    self.perturbations(split, n), cache=self.cache_frames,
                                                    swap_images=self.val_swap_images and split == "val")

    def compute_normalization(self) -> dict[str, list[float]]:
        """Mean RGB (per channel, [0, 1]) and mean densified inverse depth over training samples."""
        data = self.datasets["train"]
        rng = np.random.default_rng(self.seed)
        n = min(self.normalization_samples, len(data))
        if n == 0:
            raise DataError(f"{self.root}: the training split has no frames")
        saved = data.generator.get_state()
        rgb, depth = torch.zeros(3, dtype=torch.float64), 0.0
        for i in rng.choice(len(data), size=n, replace=False):
            sample = data.draw(int(i), jitter=False)
            rgb += sample["image"].double().mean(dim=(1, 2))
            depth += sample["depth"].double().mean().item()
        data.generator.set_state(saved)
        return {"rgb_mean": (rgb / n).tolist(), "depth_mean": [depth / n]}

    def _loader(self, split: str) -> DataLoader:
        if split not in self.datasets:
            raise ValueError(f"data.{split} is empty: list the {split} drives (folders relative to data.root)")
        data = self.datasets[split]
        trainer = self.trainer
        ranks = {"num_replicas": trainer.world_size, "rank": trainer.global_rank} if trainer else {}
        if split == "train":
            return TrainingLoader(data, DrawSampler(data, self.seed, **ranks), self._trained_batches,
                                  **self.loader_args)
        if ranks and ranks["num_replicas"] > 1:
            # every frame once: DistributedSampler's padding would count frames twice in the metrics
            sampler = UnrepeatedDistributedSampler(data, shuffle=False, **ranks)
        else:
            sampler = None
        return DataLoader(data, sampler=sampler, **self.loader_args)

    def _trained_batches(self) -> int:
        """Batches of the running epoch this rank has trained on (Lightning's progress; 0 outside a fit)."""
        return self.trainer.fit_loop.epoch_loop.batch_progress.current.processed if self.trainer else 0

    def train_dataloader(self) -> DataLoader:
        return self._loader("train")

    def val_dataloader(self) -> DataLoader:
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._loader("test")

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test")
