"""Writing synthetic drives in the KITTI raw "sync" layout, atomically and resumably.

Layout (what ``pykitti.raw(out_dir, date, drive)`` and :class:`~regnet_pl.data.kitti.KittiRawDrive` read)::

    <out>/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt
    <out>/<date>/<date>_drive_<NNNN>_sync/
        image_02/data/0000000000.png ...      image_02/timestamps.txt
        velodyne_points/data/0000000000.bin   velodyne_points/timestamps{,_start,_end}.txt
        oxts/data/0000000000.txt              oxts/timestamps.txt, oxts/dataformat.txt
        synthetic.json                        (what made the drive; "complete" once all is written)

KITTI keeps one calibration per date, so with ``rig="kitti"`` (or a calib.yaml) all drives share ``date``, numbered
0001..N; with ``rig="random"`` drive i gets its own rig and therefore its own date folder, ``date``
plus i days (2011_09_26, 2011_09_27, ...), still numbered 0001..N.

Every file is written under a hidden temporary name in its folder and renamed when complete, so an
interrupted run never leaves a file that looks whole; the timestamps files (which pykitti needs) and
the manifest's ``"complete": true`` come last, so an interrupted drive is never mistaken for a whole
one. Re-running into the same ``out_dir``: drives whose manifest says complete with the same
parameters are skipped, incomplete ones are resumed (frames already on disk are kept, they are
deterministic), and a folder holding a different drive, a calibration that differs, or data not
written by this generator is refused with a ValueError, before anything is written; so is an ``out_dir`` that
is a date folder or lies in a drive folder (the drives would nest inside it), and a run whose frames need more
than its disk has free (an upper bound, :func:`frame_bytes`).

Determinism: the same arguments give byte-identical files with the same NumPy and OpenCV versions on
the same kind of CPU (NumPy's SIMD math functions and zlib may round or compress differently
elsewhere; the geometry then still agrees to float32 precision).
"""

from __future__ import annotations

import datetime as dt
import json
import multiprocessing
import os
import re
import shutil
import threading
import time
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from regnet_pl.data.files import byte_size
from regnet_pl.data.kitti import CAM_TO_CAM, RAW_DRIVE_PATTERN, SYNTHETIC_MANIFEST
from regnet_pl.data.synthetic import oxts
from regnet_pl.data.synthetic.drive import Drive, DriveSpec, check_rig, is_rig_file
from regnet_pl.data.synthetic.lidar import HDL64E, MIN_RANGE_M, lidar_model
from regnet_pl.data.synthetic.rig import file_rig
from regnet_pl.data.synthetic.scene import IMU_HEIGHT_M, TRAFFIC
from regnet_pl.exits import program

FORMAT_VERSION = 1
MANIFEST = SYNTHETIC_MANIFEST  # the KITTI raw reader refuses a drive whose manifest is not complete
_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_DAY_START_S = 8 * 3600  # drives start at 08:00 plus 10 minutes per drive index
_CHUNK_FRAMES = 8  # frames per parallel task


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a hidden temporary file in the same folder and a rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def drive_location(date: str, index: int, rig: str) -> tuple[str, str]:
    """(date folder name, 4-digit drive number) of the drive with 0-based ``index``."""
    if rig == "random":
        day = dt.datetime.strptime(date, "%Y_%m_%d") + dt.timedelta(days=index)
        date = day.strftime("%Y_%m_%d")
    return date, f"{index + 1:04d}"


# a frame's rendering holds ~275 bytes per pixel at its peak (rays, depth and label buffers; 4K: 2.3 GB)
BYTES_PER_PIXEL = 300


def _check_memory(image_size: tuple[int, int], workers: int, rig: str) -> None:
    """Refuse an image size whose frames cannot be rendered in this machine's memory: numpy's MemoryError came as
    a traceback after the drive's folder was made, which then refused the corrected rig as another one."""
    need = BYTES_PER_PIXEL * image_size[0] * image_size[1] * workers
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not a POSIX system: no bound known
        return
    if need > total:
        raise ValueError(f"{rig}: image_size {image_size[0]}x{image_size[1]} needs about {need / 2**30:.1f} GiB to "
                         f"render ({BYTES_PER_PIXEL} bytes per pixel{f' × {workers} workers' if workers > 1 else ''}), "
                         f"more than this machine's {total / 2**30:.1f} GiB")


# a frame's files on disk at most: the PNG of a textured image hardly compresses (KITTI's rig: 1.26 MB of 1.40 MB raw),
# the scan holds at most a point per ray (1.97 MB of 2.29 MB), and each of its three files ends in a partial block
_FILE_BLOCK = 4096


def frame_bytes(drive: Drive) -> int:
    """An upper bound of one frame's bytes on disk (PNG, scan, OXTS packet) for ``drive``'s rig and LiDAR."""
    h, w = drive.rig.image_size
    return 3 * h * w + 16 * drive.lidar.beams * drive.lidar.azimuth_steps + 3 * _FILE_BLOCK


def _check_space(out_dir: Path, plan: Iterable) -> None:
    """Refuse a run whose frames cannot fit on ``out_dir``'s disk, before anything is written: a huge --frames
    was taken without a check and would render for hours into a full disk (other programs' writes failing too)."""
    need = sum(len(todo) * frame_bytes(_drive(spec)) for spec, _, _, todo, _ in plan if todo)
    if not need:
        return
    existing = next(p for p in (out_dir, *out_dir.absolute().parents) if p.exists())
    free = shutil.disk_usage(existing).free
    if need > free:
        frames = sum(len(todo) for *_, todo, _ in plan)
        raise ValueError(f"{out_dir}: the {frames} frames to write need up to {byte_size(need)}, and its disk has "
                         f"{byte_size(free)} free; give fewer --frames or --drives, or another --out")


def _check(drives: int, frames: int, seed: int, date: str, rig: str, workers: int, lidar: str, traffic: str,
           lidar_height_m: float | None) -> None:
    for key, value in (("drives", drives), ("frames", frames), ("workers", workers)):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{key}: expected a positive integer, got {value!r}")
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    check_rig(rig)
    if lidar_height_m is not None and not is_rig_file(rig):
        raise ValueError(f"lidar_height_m (--lidar-height): only with a calib.yaml rig (--rig my_rig/calib.yaml), "
                         f"not rig={rig!r}")
    if is_rig_file(rig):
        # a missing or bad calib.yaml (or height) is refused before anything is written
        _check_memory(file_rig(rig, lidar_height_m).image_size, workers, rig)
    if traffic not in TRAFFIC:
        raise ValueError(f"traffic: expected one of {', '.join(TRAFFIC)}, got {traffic!r}")
    lidar_model(lidar, np.random.default_rng(0))  # a bad name or layout file is refused before anything is written
    try:
        ok = bool(_DATE.match(date)) and dt.datetime.strptime(date, "%Y_%m_%d") is not None
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"date: expected a date as YYYY_MM_DD (like 2011_09_26), got {date!r}")
    if rig == "random" and dt.datetime.strptime(date, "%Y_%m_%d") > dt.datetime.max - dt.timedelta(days=drives):
        # each random-rig drive is a day of its own, after the last one a calendar holds
        raise ValueError(f"date: {date} leaves no room for {drives} days of random-rig drives; give an earlier one")


def _check_out(out_dir: Path) -> None:
    """Refuse an ``out_dir`` that is a KITTI date folder or lies in a drive's folder: the drives went inside it
    (``<date>/<date>/...``, ``<drive>/<date>/...``), beside or among a recording's files, where the refusal of a
    KITTI root with recorded drives does not look."""
    root = "--out is the root above the date folders: it gets <date>/<date>_drive_NNNN_sync/"
    if out_dir.exists() and not out_dir.is_dir():  # "[Errno 20] Not a directory: '<out>/<date>/...'" named no option
        raise ValueError(f"{out_dir}: exists and is not a folder; {root}")
    for folder in (out_dir, *out_dir.resolve().parents):
        if RAW_DRIVE_PATTERN.match(folder.name) and folder.is_dir():
            where = "a KITTI drive folder" if folder is out_dir else f"inside the KITTI drive folder {folder}"
            raise ValueError(f"{out_dir}: {where}; {root}")
    if (out_dir / CAM_TO_CAM).is_file():
        raise ValueError(f"{out_dir}: a KITTI date folder ({CAM_TO_CAM} in it); {root} (its parent, "
                         f"{out_dir.resolve().parent}?)")


def _frame_files(folder: Path, k: int) -> tuple[Path, Path, Path]:
    name = f"{k:010d}"
    return (
        folder / "image_02" / "data" / f"{name}.png",
        folder / "velodyne_points" / "data" / f"{name}.bin",
        folder / "oxts" / "data" / f"{name}.txt",
    )


def write_frame(drive: Drive, folder: Path, k: int) -> None:
    """Render frame ``k`` and write its image, scan and OXTS packet (each atomically)."""
    image, points = drive.frame(k)
    write_files(folder, k, image, points, oxts.format_packet(oxts.packet(drive.scene, oxts.frame_time(k))))


def write_files(folder: Path, k: int, image: np.ndarray, points: np.ndarray, packet: str) -> None:
    """Write frame ``k``'s PNG (from H×W×3 RGB), KITTI .bin (N×4 float32) and OXTS line, each atomically."""
    png, bin_, txt = _frame_files(folder, k)
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError(f"{png}: PNG encoding failed")
    atomic_write(png, encoded.tobytes())
    atomic_write(bin_, np.ascontiguousarray(points, dtype="<f4").tobytes())
    atomic_write(txt, packet.encode())


def _write_timestamps(folder: Path, date: str, spec: DriveSpec) -> None:
    start = _DAY_START_S + 600 * (spec.index % 96)
    period = 100_000_000  # ns, 10 Hz

    def lines(offset_ns: int) -> bytes:
        return "".join(
            oxts.format_timestamp(date, start, k * period + offset_ns) + "\n" for k in range(spec.frames)
        ).encode()

    # Every sensor is rendered at the OXTS instant and a sweep is instantaneous (no motion distortion): the files
    # say so (KITTI's camera lags its LiDAR by ~0.85 ms and a sweep lasts 100 ms; stamps that claimed that let a
    # deskewing move the points of a car at 11 m/s by up to 0.56 m)
    every = lines(0)
    atomic_write(folder / "oxts" / "timestamps.txt", every)
    atomic_write(folder / "image_02" / "timestamps.txt", every)
    for name in ("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt"):
        atomic_write(folder / "velodyne_points" / name, every)
    atomic_write(folder / "oxts" / "dataformat.txt", oxts.DATAFORMAT.encode())


def _drive(spec: DriveSpec) -> Drive:
    """``Drive(spec)`` with its rig read quietly: generate() gave a calib.yaml's warnings once, before anything was
    written, and each drive (and worker) would give them again. Here, not in Drive.rig: a Python user's Drive gave
    none at all."""
    drive = Drive(spec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        drive.rig  # noqa: B018 - a cached_property: read once, here
    return drive


def _manifest(spec: DriveSpec, date: str, complete: bool) -> dict:
    return {
        "generator": "regnet_pl.data.synthetic",
        "format_version": FORMAT_VERSION,
        "seed": int(spec.seed),
        "drive_index": spec.index,
        "frames": spec.frames,
        "rig": _rig_record(spec),
        "lidar": Drive(spec).lidar.record(),
        "traffic": spec.traffic,
        "date": date,
        "complete": complete,
    }


_RIG_KEYS = ("K", "image_size", "T_cam_velo", "lidar_height_m")


def _rig_record(spec: DriveSpec) -> str | dict:
    """The rig's name, or for a calib.yaml its file and what was read from it (the file may change later)."""
    if not is_rig_file(spec.rig):
        return spec.rig
    rig = _drive(spec).rig
    return {"file": os.path.abspath(spec.rig), "K": rig.K.tolist(), "image_size": list(rig.image_size),
            "T_cam_velo": rig.T_cam_velo.tolist(),
            "lidar_height_m": IMU_HEIGHT_M + float(np.linalg.inv(rig.T_velo_imu)[2, 3])}


def _rig_changes(have: dict, want: dict) -> list[str]:
    """Which of K, image_size, T_cam_velo differ between two calib.yaml records (to 1e-9: the matrices are
    products, which another BLAS may round in the last bit)."""
    def same(a: object, b: object) -> bool:
        try:
            return np.shape(a) == np.shape(b) and np.allclose(a, b, rtol=1e-9, atol=1e-9)
        except (TypeError, ValueError):
            return False
    return [k for k in _RIG_KEYS if not same(have.get(k), want.get(k))]


def _same_rig_file(have: object, want: object) -> bool:
    """The same camera and mounting from a calib.yaml named another way (another path, a copy)."""
    return isinstance(have, dict) and isinstance(want, dict) and not _rig_changes(have, want)


def _layout(record: dict) -> tuple:
    return record.get("elevations_deg"), record.get("azimuth_steps"), record.get("min_range_m", MIN_RANGE_M)


def _difference(key: str, have, want) -> str:
    if key == "lidar":  # a name, not 64 angles; the same name with other angles is an edited layout file
        have_name = have.get("name") if isinstance(have, dict) else have
        if have_name == want["name"]:
            return f"lidar {want['name']!r} with other elevations, azimuth steps or minimum range"
        return f"lidar={have_name!r} (asked {want['name']!r})"
    if key == "rig" and (isinstance(want, dict) or isinstance(have, dict)):  # a calib.yaml, not its matrices
        have_name, want_name = (r.get("file") if isinstance(r, dict) else r for r in (have, want))
        if isinstance(have, dict) and isinstance(want, dict):
            other = "" if have_name == want_name else f" than {have_name!r} had"
            return f"rig {want_name!r} with another {', '.join(_rig_changes(have, want))}{other}"
        return f"rig={have_name!r} (asked {want_name!r})"
    return f"{key}={have!r} (asked {want!r})"


def _calibration_files(spec: DriveSpec) -> dict[str, str]:
    rig = _drive(spec).rig
    return {
        "calib_cam_to_cam.txt": rig.cam_to_cam,
        "calib_velo_to_cam.txt": rig.velo_to_cam,
        "calib_imu_to_velo.txt": rig.imu_to_velo,
    }


def _inspect(out_dir: Path, spec: DriveSpec, date: str, drive_no: str) -> tuple[Path, bool]:
    """What is on disk for this drive → (folder, complete); a ValueError if it must not be touched."""
    date_dir = out_dir / date
    folder = date_dir / f"{date}_drive_{drive_no}_sync"
    manifest = folder / MANIFEST
    if manifest.is_file():
        try:
            have = json.loads(manifest.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(
                f"{manifest}: unreadable manifest ({err}); delete the drive folder to regenerate it"
            ) from err
        if not isinstance(have, dict) or have.get("complete") not in (True, False):
            # the loader reads only `complete: true`; any other value would be skipped here and refused there
            raise ValueError(f"{manifest}: not a manifest of `regnet synth` (a mapping with complete: true or "
                             f"false); delete the drive folder to regenerate it")
        want = _manifest(spec, date, complete=False)
        # manifests from before the LiDAR and the traffic could be chosen
        have.setdefault("lidar", HDL64E.record())
        have.setdefault("traffic", "light")
        if isinstance(have["lidar"], dict) and _layout(have["lidar"]) == _layout(want["lidar"]):
            have["lidar"] = want["lidar"]  # the same layout under another name (a path given another way)
        if _same_rig_file(have.get("rig"), want["rig"]):
            have["rig"] = want["rig"]
        diff = [_difference(k, have.get(k), v) for k, v in want.items() if k != "complete" and have.get(k) != v]
        if diff:
            raise ValueError(
                f"{folder}: already holds another synthetic drive: {', '.join(diff)}; "
                "delete it or choose another --out"
            )
        if have["complete"]:
            return folder, True
    elif folder.exists() and any(folder.iterdir()):
        raise ValueError(
            f"{folder}: exists and was not written by `regnet synth` (no {MANIFEST}); refusing to "
            "overwrite it, choose another --out"
        )
    # recorded drives beside it, on any date (a KITTI root): a fit on the folder would mix synthetic and real drives
    # without a word
    foreign = sorted(d for d in out_dir.glob("*/*_drive_*_sync")
                     if d.is_dir() and not (d / MANIFEST).is_file() and any(d.iterdir()))
    if foreign:
        more = f" (and {len(foreign) - 1} more)" if len(foreign) > 1 else ""
        raise ValueError(f"{foreign[0]}: a drive not written by `regnet synth`{more}; a fit on the folder "
                         "would train on synthetic and recorded drives together: choose another --out")
    for name, text in _calibration_files(spec).items():
        path = date_dir / name
        if path.is_file() and path.read_bytes() != text.encode():  # bytes: a non-UTF-8 file differs too
            raise ValueError(
                f"{path}: exists with a different calibration than this drive's rig ({spec.rig}); "
                "choose another --out (or --date)"
            )
    return folder, False


def _setup(spec: DriveSpec, date: str, folder: Path) -> None:
    """Calibration files of the date (if absent), the drive's folders, and its 'incomplete' manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in _calibration_files(spec).items():
        path = folder.parent / name
        if not path.is_file():
            atomic_write(path, text.encode())
    for sub in ("image_02/data", "velodyne_points/data", "oxts/data"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for stale in folder.rglob(".*.tmp-*"):  # left by a killed run
        stale.unlink()
    atomic_write(folder / MANIFEST, json.dumps(_manifest(spec, date, complete=False), indent=2).encode())


def _finish(folder: Path, spec: DriveSpec, date: str) -> None:
    _write_timestamps(folder, date, spec)
    atomic_write(folder / MANIFEST, json.dumps(_manifest(spec, date, complete=True), indent=2).encode())


PARENT_POLL_S = 0.5  # how often a worker looks whether the run that started it is still there


def _end_with_parent(parent: int) -> None:
    """Worker initializer: end this worker once process ``parent`` (the run) is gone. A run killed by SIGKILL, SIGTERM
    or the OOM killer left its workers waiting for work forever, each holding its memory and the run's stdout."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)  # any file it was writing is a hidden temporary, removed by the next run

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


def _render_chunk(spec: DriveSpec, folder: str, frames: list[int]) -> int:
    cv2.setNumThreads(1)
    drive = _drive(spec)
    for k in frames:
        write_frame(drive, Path(folder), k)
    return len(frames)


def _missing(folder: Path, frames: int) -> list[int]:
    return [k for k in range(frames) if not all(p.is_file() for p in _frame_files(folder, k))]


def generate(
    out_dir: Path | str,
    drives: int,
    frames: int,
    seed: int,
    date: str = "2011_09_26",
    rig: str = "kitti",
    workers: int = 1,
    progress: bool = True,
    lidar: str = "hdl64e",
    traffic: str = "light",
    lidar_height_m: float | None = None,
    on_frame: Callable[[], None] | None = None,
) -> list[Path]:
    """Write ``drives`` synthetic drives of ``frames`` frames each under ``out_dir``; → their drive folders.

    Same arguments → byte-identical files (``workers`` does not change them). ``rig``: "kitti" (KITTI's
    2011_09_26 rig for all drives), "random" (a plausible other rig per drive, see :mod:`.rig`) or an own rig's
    calib.yaml (its camera and mounting for all drives, :func:`~regnet_pl.data.synthetic.rig.file_rig`).
    ``lidar``: the LiDAR's beam layout, a name of :data:`~regnet_pl.data.synthetic.lidar.LIDARS` ("hdl64e", the
    data sheet's HDL-64E; "hdl64e-kitti", the one in KITTI's car; "random", one per drive) or a YAML file
    (:func:`~regnet_pl.data.synthetic.lidar.load_lidar`); it changes the scans only, not the streets or images.
    ``traffic``: "light" (cars) or "heavy" (denser, 30 % lorries and buses, always a vehicle close ahead).
    ``lidar_height_m``: with a calib.yaml rig, the LiDAR's height above the road (default: KITTI's 1.73 m).
    ``on_frame`` is called after each frame is written (for tests and progress hooks).
    """
    _check(drives, frames, seed, date, rig, workers, lidar, traffic, lidar_height_m)
    out_dir = Path(out_dir)
    _check_out(out_dir)
    plan = []
    for i in range(drives):  # check every drive before writing anything
        spec = DriveSpec(int(seed), i, frames, rig, lidar, traffic,
                         None if lidar_height_m is None else float(lidar_height_m))
        d, number = drive_location(date, i, rig)
        plan.append((spec, d, *_inspect(out_dir, spec, d, number)))
    plan = [
        (spec, d, folder, [] if complete else _missing(folder, frames), complete)
        for spec, d, folder, complete in plan
    ]
    _check_space(out_dir, plan)
    for spec, d, folder, _, complete in plan:
        if not complete:
            _setup(spec, d, folder)

    total = drives * frames
    # nothing to write: the line below says so, and a bar would only jump to 100 %
    nothing = all(not todo for *_, todo, _ in plan)
    with tqdm(total=total, desc=f"{program()} synth", unit="frame", disable=not progress or nothing) as bar:
        bar.update(sum(frames - len(todo) for *_, todo, _ in plan))
        if progress:
            # one line for all complete drives: a rerun over 400 written drives would otherwise print 400
            skipped = sum(complete for *_, complete in plan)
            if skipped:
                bar.write(f"{program()} synth: {out_dir}: {skipped} of {drives} drives ({date}) already complete, "
                          "skipped")
            for _, _, folder, todo, complete in plan:
                if not complete and len(todo) < frames:
                    bar.write(f"{program()} synth: {folder}: resumed ({frames - len(todo)} frames kept)")

        def done(n: int) -> None:
            bar.update(n)
            for _ in range(n):
                if on_frame is not None:
                    on_frame()

        # each drive is finished (timestamps, manifest) as soon as its frames are written: an interrupted run keeps
        # the drives it completed readable, not only resumable
        if workers == 1:
            for spec, d, folder, todo, complete in plan:
                drive = _drive(spec) if todo else None
                for k in todo:
                    write_frame(drive, folder, k)
                    done(1)
                if not complete:
                    _finish(folder, spec, d)
        else:
            _parallel(plan, workers, done)
    return [folder for _, _, folder, _, _ in plan]


def _parallel(plan: Iterable, workers: int, done: Callable[[int], None]) -> None:
    tasks, left, drives = [], {}, {}
    for spec, d, folder, todo, complete in plan:
        chunks = [todo[i : i + _CHUNK_FRAMES] for i in range(0, len(todo), _CHUNK_FRAMES)]
        tasks += [(spec, str(folder), chunk) for chunk in chunks]
        left[str(folder)], drives[str(folder)] = len(chunks), (spec, d, folder)
        if not chunks and not complete:  # its frames were all written by an interrupted run
            _finish(folder, spec, d)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_end_with_parent,
                             initargs=(os.getpid(),)) as pool:
        pending = {pool.submit(_render_chunk, *task): task[1] for task in tasks}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    done(f.result())
                    folder = pending.pop(f)
                    left[folder] -= 1
                    if left[folder] == 0:  # the drive's last chunk
                        spec, d, path = drives[folder]
                        _finish(path, spec, d)
        except BaseException:
            # a Ctrl-C, SIGTERM or a chunk's error: the pool's exit rendered every chunk not yet started first, all
            # the drives left (minutes to hours), before the run stopped; only the chunks under way finish now.
            # Cancelled here, not by shutdown(cancel_futures=True): the exit's own shutdown undid that before the
            # pool's thread read it
            for f in pending:
                f.cancel()
            raise
