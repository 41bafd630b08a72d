"""``regnet evaluate``: a cascade under the paper's protocol (Sec. IV-D), tracked in MLflow.

Protocol: decalibration φ_p (row p of a perturbation CSV) is fixed for one pass over the test sequence(s)
(``H_init = H_gt · φ_p`` for every frame), then the next row; N passes (100 in the paper). Frames are
loaded once, in batches, and every pass runs on the batch already in memory.

Reported after each stage (stage 0 = before the cascade, i.e. H_init), on the residual
``inverse(H_gt) · Ĥ`` (see :func:`regnet_pl.geometry.pose_error`):

* ``single``: every (pass, frame) estimate on its own — single-shot calibration;
* ``filtered``: one estimate per (pass, sequence) from :func:`regnet_pl.filtering.filter_estimates`
  (median by default, the paper's best) over the sequence's frames;

each as the mean and median of the per-axis absolute errors (``roll_deg`` … ``z_m``), of the geodesic
angle (``angle_deg``) and translation norm (``translation_m``), the per-axis bias (``roll_deg_bias`` …
``z_m_bias``, the mean signed residual: a bias as large as the mean error is an offset that filtering cannot
remove), success rates ``success_1deg_2.5cm`` and ``success_2deg_5cm`` (both bounds met), and each stage's
time per frame. Results go to a JSON file (atomic), a printed table, and one MLflow run: metrics
``eval/single/<name>`` and ``eval/filtered/<name>`` with step = stage index, ``eval/time_ms_per_frame`` (stages
1…S), ``eval/cascade_ms_per_frame`` or ``eval/baseline_prepare_ms_per_frame`` and
``eval/baseline_joint_ms_per_frame`` (step 0: what to compare across methods); the cascade and perturbation files
as params and artifacts; the plots of :mod:`regnet_pl.plots`.

Classical baselines (``--method edge|mi``, :mod:`regnet_pl.baselines`) run under the same protocol and
report the same fields, with stage 1 named after the method. They are multi-frame methods, so their
counterpart of the filtered row is not a median of per-frame estimates but a joint estimate: each
sequence is split into windows of at most ``--window`` consecutive frames (balanced,
:func:`regnet_pl.baselines.protocol.split_windows`), every window of every pass is estimated jointly from
``H_init``, and every frame of the window is scored with the window's estimate (``filter: "joint"``;
counts are P·F). So the joint row weighs every frame alike and holds one estimate per window, where the cascade's
filtered row holds one per sequence and pass (a longer sequence counts no more): the two agree in weighting only
for sequences of one window each and of equal length, as the KITTI sample (one drive of 10 frames) is.
``single`` is every frame estimated on its own. Each window is prepared once for all
passes; that preparation's time is ``time.baseline_prepare_ms_per_frame``, the joint estimates'
``time.baseline_joint_ms_per_frame``, the single-frame estimates' the stage's ``time_ms_per_frame``.

``--refine edge`` appends a stage ``refine_edge`` to the cascade, edge alignment with
:data:`regnet_pl.baselines.REFINE_SEARCH` (a small search: the cascade is already close):

* ``single``: each frame refined on its own from its own single-shot cascade estimate — still a
  single-shot calibration;
* ``filtered``: each window refined jointly from its sequence's filtered cascade estimate, the windows of
  a sequence then combined by ``--filter`` (one window: its estimate), so the row keeps one estimate per
  (pass, sequence) like the cascade's filtered rows.

``--swap-images`` runs the cascade's stages again with every frame's camera image replaced by another
frame's (:mod:`regnet_pl.ablation`) and adds ``image_swap``: those stages' results (MLflow
``eval/swapped_images/...``) and ``camera_dependence``, the final cascade stage's per-axis mean errors
with the own and the swapped image. A refine stage is not re-run.

Every cascade evaluation also reports ``live_channels``: per RegNet stage, the fraction of its RGB and depth
stream channels that fired on some frame (:func:`regnet_pl.ablation.stream_liveness`; MLflow
``eval/rgb_live_channels`` and ``eval/depth_live_channels`` by stage). A dead stream (0) is printed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from torch import Tensor

from regnet_pl import baselines
from regnet_pl.ablation import SWAP, SwappedImages, camera_dependence, stream_liveness
from regnet_pl.baselines.protocol import DEFAULT_WINDOW, Window, WindowRun, run_windows
from regnet_pl.cascade import Cascade, CascadeError
from regnet_pl.data.decalibration import read_perturbations
from regnet_pl.data.files import atomic_write_text, check_output_path, sha256_file
from regnet_pl.data.frame import DataError, Frame, FrameSource
from regnet_pl.data.rig import MAX_CAMERA_DISTANCE_M, check_not_source
from regnet_pl.exits import program, say_error
from regnet_pl.filtering import METHODS, filter_estimates
from regnet_pl.geometry import se3_to_params
from regnet_pl.protocol import (
    SUCCESS,
    ProtocolRun,
    data_config_files,
    filtered_estimates,
    open_sequences,
    run_protocol,
    summarize,
)
from regnet_pl.report import log_to_mlflow, make_plots, print_tables
from regnet_pl.runtime import add_threads_argument, resolve_device, set_threads
from regnet_pl.tracking import (
    DEFAULT_TRACKING_URI,
    TrackingError,
    check_tracking_uri,
    provenance,
    redact,
    ui_hint,
)

__all__ = ["DEFAULT_EXPERIMENT", "METHODS_EVALUATED", "REFINE_METHODS", "evaluate", "evaluate_baseline", "main",
           "refine_cascade", "run_baseline"]

DEFAULT_EXPERIMENT = "regnet-evaluate"
METHODS_EVALUATED = ("cascade", *baselines.METHODS)
REFINE_METHODS = ("edge",)  # REFINE_SEARCH is tuned for the edge score; MI is ~10x slower per estimate
# 2: method, baseline, refine; cascade None for a baseline. 3: image_swap. 4: live_channels. 5: the stages' *_bias.
# 6: rotation_axis_mean_deg, translation_axis_mean_m (the paper's measure)
FORMAT_VERSION = 6


def default_plots_dir(out: Path) -> Path:
    """Where the plots go without --plots-dir: ``<results stem>_plots/`` beside the results JSON."""
    return out.with_name(out.stem + "_plots")


def refine_cascade(run: ProtocolRun, filtered: tuple[Tensor, Tensor], sources: Sequence[FrameSource],
                   method: str, window: int, filter_method: str, search: baselines.SearchConfig,
                   device: torch.device | str = "cpu", progress: bool = True) -> tuple[ProtocolRun,
                                                                                     tuple[Tensor, Tensor],
                                                                                     WindowRun]:
    """``run`` and ``filtered`` (as :func:`filtered_estimates`) with one more stage, ``refine_<method>``.

    Single-shot: every frame refined on its own from its last-stage estimate; filtered: every window
    of ``window`` frames refined jointly from its sequence's last-stage filtered estimate, a sequence's
    windows combined by ``filter_method`` relative to its H_init. ``sources`` are the run's sequences.
    """
    P, S1 = run.T.shape[0], run.T.shape[2]
    T_filtered, gts = filtered
    order = run.sequence.unique(sorted=True).tolist()  # the column of each sequence in T_filtered

    def starts(w: Window, frames: Sequence[Frame]) -> tuple[Tensor, Tensor]:
        return (run.T[:, w.frames.start:w.frames.stop, S1 - 1],
                T_filtered[:, order.index(w.sequence), S1 - 1])

    windows = run_windows(method, sources, starts, P, window, search, progress, desc=f"refine {method}",
                          device=device)
    per_sequence = []
    for q in order:
        H_init = run.T[:, int((run.sequence == q).nonzero()[0, 0]), 0]
        joint = windows.T_joint[:, [w.index for w in windows.windows if w.sequence == q]]
        per_sequence.append(filter_estimates(joint, H_init, filter_method))
    run = replace(run, T=torch.cat([run.T, windows.T_single[:, :, None]], dim=2),
                  seconds=np.append(run.seconds, windows.seconds["single"]),
                  stages=[*run.stages, (f"refine_{method}", None, None)],
                  wall_seconds=run.wall_seconds + windows.wall_seconds)
    return run, (torch.cat([T_filtered, torch.stack(per_sequence, 1)[:, :, None]], dim=2), gts), windows


def run_baseline(method: str, sources: Sequence[FrameSource], phis: Tensor, window: int,
                 search: baselines.SearchConfig | None = None, device: torch.device | str = "cpu",
                 progress: bool = True, **options: object) -> tuple[ProtocolRun, tuple[Tensor, Tensor], WindowRun]:
    """A baseline under the protocol: (the run, stage 1 = single-frame estimates; P×F×2×4×4 "filtered"
    estimates, every frame with its window's joint estimate, with the F×4×4 ground truth; the raw run).

    options: the method's ``estimate`` options (e.g. ``max_points`` of MI)."""
    P = len(phis)

    def starts(w: Window, frames: Sequence[Frame]) -> tuple[Tensor, Tensor]:
        T_gt = torch.from_numpy(np.stack([f.T_cam_velo for f in frames])).double()
        return T_gt[None] @ phis[:, None], T_gt[0] @ phis

    windows = run_windows(method, sources, starts, P, window, search, progress, overlay_frames=3,
                          desc=f"{program()} evaluate --method {method}", device=device, **options)
    H_init = windows.T_gt[None] @ phis[:, None]
    gt = windows.T_gt.expand(P, -1, 4, 4).reshape(-1, 4, 4)
    run = ProtocolRun(torch.stack([H_init, windows.T_single], dim=2), windows.T_gt, windows.sequence,
                      np.array([windows.seconds["single"]]), phis, [(method, None, None)],
                      {method: windows.T_single.reshape(-1, 4, 4)}, H_init.reshape(-1, 4, 4), gt,
                      windows.overlay_frames, windows.wall_seconds)
    return run, (torch.stack([H_init, windows.joint_per_frame()], dim=2), windows.T_gt), windows



def _check_window(window: int) -> None:
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"--window must be a positive number of frames, got {window!r}")


def _check_refine(refine: str | None, filter_method: str | None) -> None:
    if refine is None:
        return
    if refine not in REFINE_METHODS:
        raise ValueError(f"--refine: unknown method {refine!r}; expected one of {list(REFINE_METHODS)}")
    if filter_method is None:
        raise ValueError(f"--refine {refine} starts from the filtered cascade estimate: it needs --filter "
                         f"{' or '.join(METHODS)}, not none")


def _warn_if_edited(perturbations: Path) -> None:
    """Warn when a perturbation file listed in the ``SHA256SUMS`` beside it (conf/perturbations/: the shipped
    draws) differs from its listed hash: an edited file's results were logged as those of the shipped draws."""
    sums = Path(perturbations).parent / "SHA256SUMS"
    try:
        listed = dict(reversed(line.split(maxsplit=1)) for line in sums.read_text().splitlines() if line.strip())
    except (OSError, ValueError):
        return
    want = listed.get(Path(perturbations).name)
    if want is not None and sha256_file(perturbations) != want:
        warnings.warn(f"{perturbations}: differs from the draws {sums} lists for it (edited?): its results are not "
                      "comparable with the shipped ones; restore it (git checkout) or copy it elsewhere to use other "
                      "draws", stacklevel=3)


def _read_passes(perturbations: Path, passes: int | None) -> tuple[Tensor, int]:
    """The first ``passes`` decalibrations (P×4×4) of the perturbation CSV (default: all) and its rows."""
    phis = read_perturbations(perturbations)
    _warn_if_edited(perturbations)  # after the read, which names a missing or bad file as a perturbation file
    farthest = float(se3_to_params(phis)[:, 3:].abs().max())
    if farthest > MAX_CAMERA_DISTANCE_M:  # a baseline has no trained range to warn by, and searched in vain
        warnings.warn(f"{perturbations}: its decalibrations reach ±{farthest:.3g} m, farther than a camera sits from "
                      f"its LiDAR ({MAX_CAMERA_DISTANCE_M:g} m): a file in cm where metres belong?", stacklevel=3)
    rows = len(phis)
    passes = rows if passes is None else passes
    if not 1 <= passes <= rows:
        raise ValueError(f"--passes must be between 1 and the {rows} rows of {perturbations}, got {passes}")
    return phis[:passes], rows


def _baseline_fields(method: str | None, window: int, search: baselines.SearchConfig, windows: WindowRun | None,
                     options: dict[str, object] | None = None) -> tuple[dict[str, Any] | None,
                                                                         dict[str, float | None]]:
    """(the results' ``baseline`` / ``refine`` entry, the baseline's share of ``time``); Nones without one."""
    if windows is None:
        return None, {"baseline_prepare_ms_per_frame": None, "baseline_joint_ms_per_frame": None}
    P, F = windows.T_single.shape[:2]
    return ({"method": method, "window": window, "search": asdict(search), "options": dict(options or {}),
             "kept_start": windows.kept_start},
            {"baseline_prepare_ms_per_frame": windows.seconds["prepare"] * 1e3 / F,
             "baseline_joint_ms_per_frame": windows.seconds["joint"] * 1e3 / (P * F)})


def _results(method: str, sources: Sequence[FrameSource], run: ProtocolRun, perturbations: Path, rows: int,
             crop: tuple[int, int] | None, **fields: Any) -> dict[str, Any]:
    """The results every method shares, around ``fields`` (cascade, baseline, refine, filter, device,
    batch_size, time, stages)."""
    params = se3_to_params(run.phis)
    return {
        "format": FORMAT_VERSION,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "provenance": provenance(),
        "method": method,
        "data": {"sequences": [{"name": s.name, "folder": str(getattr(s, "folder", "")), "frames": len(s)}
                               for s in sources],
                 "frames": int(run.T.shape[1]), "crop": list(crop) if crop else None},
        "perturbations": {"file": str(perturbations), "sha256": sha256_file(perturbations), "rows": rows,
                          "passes": len(run.phis),
            "max_abs_rotation_deg": float(torch.rad2deg(params[:, :3]).abs().max()),
            "max_abs_translation_m": float(params[:, 3:].abs().max())},
        **fields,
        "success_thresholds": [{"name": n, "angle_deg": a, "translation_m": t} for n, a, t in SUCCESS],
    }


def _report(results: dict[str, Any], run: ProtocolRun, filtered: tuple[Tensor, Tensor] | None,
            min_depth: float, inputs: Sequence[Path], out: Path | None, plots_dir: Path | None,
            tracking_uri: str | None, experiment: str, run_name: str | None, parent_run_id: str | None,
            console: Console | None) -> dict[str, Any]:
    """Table, plots, MLflow run (unless no URI) and JSON (if ``out``) of finished ``results``."""
    print_tables(results, console)
    plot_dir = plots_dir or (default_plots_dir(out) if out else None)
    # the plots are drawn aside and moved in only once the MLflow run is logged: a failure leaves the earlier
    # results as they were, not new plots beside an old JSON
    if plot_dir is not None:
        plot_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".regnet-eval-", dir=None if plot_dir is None else plot_dir.parent) as tmp:
        files = make_plots(run, filtered, Path(tmp), min_depth)
        results["plots"] = [f.name if plot_dir is None else str(plot_dir / f.name) for f in files]
        failed = None
        if tracking_uri:
            results["mlflow"] = {"tracking_uri": redact(tracking_uri), "experiment": experiment, "run_id": None}
            try:
                log_to_mlflow(results, files, [p for p in inputs if p.is_file()], tracking_uri, experiment,
                              run_name, parent_run_id, results_json=Path(tmp) / "results.json")
            except Exception as err:  # noqa: BLE001 - a lost server must not lose an hour of evaluation
                failed = redact(f"{type(err).__name__}: {(str(err).strip().splitlines() or [''])[0]}")
                results["mlflow"]["error"] = failed
        if plot_dir is not None:
            _publish_plots(files, plot_dir)
        if out:
            atomic_write_text(out, json.dumps(results, indent=2) + "\n")
    if failed:
        kept = f"the results are in {out}" if out else "give --out to keep the results"
        raise TrackingError(f"logging to MLflow at {redact(tracking_uri or '')} failed ({failed}); {kept}")
    return results


_PLOT_PATTERNS = ("fig5_*.png", "fig7_*.png", "overlay_*.png")  # what make_plots writes


def _publish_plots(files: Sequence[Path], plot_dir: Path) -> None:
    """Move finished plots into ``plot_dir``, removing the plots of an earlier evaluation there that this one
    does not replace (overlays of other frames would otherwise pass for this run's)."""
    plot_dir.mkdir(exist_ok=True)
    names = {f.name for f in files}
    for pattern in _PLOT_PATTERNS:
        for old in plot_dir.glob(pattern):
            if old.name not in names:
                old.unlink()
    for f in files:
        os.replace(f, plot_dir / f.name)


def _warn_beyond_first_range(cascade: Cascade, phis: Tensor, perturbations: Path) -> None:
    """A warning when the decalibrations reach beyond the first expert's range: a ±5° expert given the ±20° file,
    or a CSV typed in cm where metres belong, reports errors of inputs no stage was trained on."""
    first = cascade.experts[0]
    if first.max_rotation_deg is None or first.max_translation_m is None:
        return
    params = se3_to_params(phis)
    rot, trans = math.degrees(float(params[:, :3].abs().max())), float(params[:, 3:].abs().max())
    if rot > first.max_rotation_deg * 1.01 or trans > first.max_translation_m * 1.01:
        warnings.warn(f"{perturbations}: its decalibrations reach ±{rot:.3g}° / ±{trans:.3g} m, beyond the first "
                      f"expert's range ±{first.max_rotation_deg:g}° / ±{first.max_translation_m:g} m "
                      f"({first.source}): those frames measure the cascade outside what it was trained on",
                      stacklevel=2)


def _check_outputs(out: Path | None, plots_dir: Path | None, sources: Sequence[Any], files: Sequence[Path]) -> None:
    """Refuse outputs that would replace an input (data, its config and split, calibration, cascade, checkpoint,
    perturbations) or land in a data folder, before the protocol runs."""
    for path, option in ((out, "--out"), (plots_dir or (default_plots_dir(out) if out else None), "--plots-dir")):
        if path is not None:
            check_not_source(path, option, sources, files)


def evaluate(cascade: Cascade, cascade_file: Path, data: Sequence[str], perturbations: Path,
             passes: int | None = None, filter_method: str | None = "median", batch_size: int = 16,
             out: Path | None = None, plots_dir: Path | None = None,
             tracking_uri: str | None = DEFAULT_TRACKING_URI, experiment: str = DEFAULT_EXPERIMENT,
             run_name: str | None = None, parent_run_id: str | None = None, progress: bool = True,
             console: Console | None = None, refine: str | None = None, window: int = DEFAULT_WINDOW,
             refine_search: baselines.SearchConfig = baselines.REFINE_SEARCH,
             swap_images: bool = False) -> dict[str, Any]:
    """The whole evaluation: protocol, summary, table, JSON (if ``out``), plots, MLflow (unless no URI).

    refine: a baseline method (``"edge"``) run as a last stage over windows of ``window`` frames, with
    ``refine_search`` (see the module docstring).
    swap_images: run the cascade's stages a second time with :class:`~regnet_pl.ablation.SwappedImages`
    (another frame's camera image) and report ``image_swap`` (see :mod:`regnet_pl.ablation`).
    """
    if filter_method is not None and filter_method not in METHODS:
        raise ValueError(f"--filter must be one of {(*METHODS, 'none')}, got {filter_method!r}")
    _check_refine(refine, filter_method)
    _check_window(window)
    phis, rows = _read_passes(perturbations, passes)
    _warn_beyond_first_range(cascade, phis, perturbations)
    sources = open_sequences(data, cascade.crop)
    _check_outputs(out, plots_dir, sources,
                   [Path(cascade_file), perturbations, *cascade.input_files(), *data_config_files(data)])
    swapped_sources = [SwappedImages(s) for s in sources] if swap_images else None  # fails early on 1 frame
    with stream_liveness(cascade) as live:
        run = run_protocol(cascade, sources, phis, batch_size=batch_size, progress=progress)
    live_channels = [{"stage": i, "name": e.name, **{s: float(m.compute()) for s, m in streams.items()}}
                     for i, (e, streams) in enumerate(zip(cascade.experts, live, strict=True), 1) if streams]
    P, F = run.T.shape[:2]
    cascade_ms = float(run.seconds.sum() * 1e3 / (P * F))
    filtered = filtered_estimates(run, filter_method) if filter_method else None
    image_swap = None
    if swapped_sources is not None:
        swapped = run_protocol(cascade, swapped_sources, phis, batch_size=batch_size, progress=progress,
                               fig5_items=0, overlay_frames=0)
        swapped_stages = summarize(swapped, filtered_estimates(swapped, filter_method) if filter_method else None)
        image_swap = {"swap": SWAP, "stages": swapped_stages, "wall_s": swapped.wall_seconds,
                      "camera_dependence": camera_dependence(summarize(run, filtered), swapped_stages)}
    windows = None
    if refine is not None:
        run, filtered, windows = refine_cascade(run, filtered, sources, refine, window, filter_method,
                                                refine_search, cascade.device, progress)
    refine_entry, baseline_times = _baseline_fields(refine, window, refine_search, windows)
    results = _results(
        "cascade", sources, run, perturbations, rows, cascade.crop,
        cascade={**cascade.describe(), "file": str(cascade_file),
                 "sha256": sha256_file(cascade_file) if cascade_file.is_file() else None},
        baseline=None, refine=refine_entry, filter=filter_method, device=str(cascade.device),
        batch_size=batch_size,
        time={"wall_s": run.wall_seconds, "cascade_ms_per_frame": cascade_ms, **baseline_times},
        stages=summarize(run, filtered), image_swap=image_swap, live_channels=live_channels)
    return _report(results, run, filtered, cascade.experts[0].preprocessing.min_depth,
                   [cascade_file, perturbations], out, plots_dir, tracking_uri, experiment, run_name,
                   parent_run_id, console)


def evaluate_baseline(method: str, data: Sequence[str], perturbations: Path, passes: int | None = None,
                      window: int = DEFAULT_WINDOW, search: baselines.SearchConfig | None = None,
                      device: torch.device | str = "cpu", out: Path | None = None, plots_dir: Path | None = None,
                      tracking_uri: str | None = DEFAULT_TRACKING_URI, experiment: str = DEFAULT_EXPERIMENT,
                      run_name: str | None = None, parent_run_id: str | None = None, progress: bool = True,
                      console: Console | None = None, **options: object) -> dict[str, Any]:
    """:func:`evaluate` for a classical baseline (``"edge"``, ``"mi"``) on the uncropped frames.

    search: None for the method's default; device: where candidates are scored; options: the method's
    ``estimate`` options (e.g. ``max_points`` of MI).
    """
    if method not in baselines.METHODS:
        raise ValueError(f"--method: unknown baseline {method!r}; expected one of {list(METHODS_EVALUATED)}")
    _check_window(window)
    search = baselines.METHODS[method].SEARCH if search is None else search
    phis, rows = _read_passes(perturbations, passes)
    sources = open_sequences(data, None)
    _check_outputs(out, plots_dir, sources, [perturbations, *data_config_files(data)])
    run, filtered, windows = run_baseline(method, sources, phis, window, search, device, progress, **options)
    entry, baseline_times = _baseline_fields(method, window, search, windows, options)
    results = _results(
        method, sources, run, perturbations, rows, None, cascade=None, baseline=entry, refine=None,
        filter="joint", device=str(device), batch_size=None,
        time={"wall_s": run.wall_seconds, "cascade_ms_per_frame": None, **baseline_times},
        stages=summarize(run, filtered), image_swap=None, live_channels=None)
    return _report(results, run, filtered, baselines.METHODS[method].MIN_DEPTH_M, [perturbations], out,
                   plots_dir, tracking_uri, experiment, run_name, parent_run_id, console)


# --------------------------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} evaluate",
        description="Evaluate a cascade, or a classical baseline, with the paper's protocol: each "
        "perturbation-CSV row is a decalibration fixed for one pass over the test sequence(s); errors "
        "single-shot and temporally filtered after each stage; a table, a JSON file and an MLflow run with "
        "plots. See docs/baselines.md for --method edge|mi and --refine edge.")
    p.add_argument("--method", default="cascade", choices=METHODS_EVALUATED,
                   help="what to evaluate: the learned cascade (default), or a classical baseline on the "
                   "uncropped frames: edge (Levinson & Thrun edge alignment) or mi (Pandey et al. mutual "
                   "information, ~10 s per estimate); a baseline's filtered row is its joint estimate over "
                   "each window of --window frames")
    p.add_argument("--cascade", type=Path,
                   help="cascade file, e.g. conf/cascade/offline.yaml (required with --method cascade)")
    p.add_argument("--data", required=True, nargs="+",
                   help="test drive / sequence / own-rig folder(s) (globs allowed) or one data config YAML "
                   "(its data.root + data.test)")
    p.add_argument("--perturbations", required=True, type=Path,
                   help="perturbation CSV (id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m), e.g. "
                   "conf/perturbations/synthetic_test_20deg_1.5m.csv")
    p.add_argument("--passes", type=int, help="number of passes = CSV rows used (default: all rows)")
    p.add_argument("--filter", choices=(*METHODS, "none"),
                   help="the cascade's temporal filter over each sequence (default median, the paper's best)")
    p.add_argument("--refine", metavar="METHOD",
                   help="with --method cascade: one more stage, refine_METHOD, refining the cascade's "
                   "estimates with a small search of a baseline (only edge: --refine edge): single-shot per "
                   "frame, filtered jointly per window from the filtered cascade estimate")
    p.add_argument("--window", type=int,
                   help=f"frames per joint baseline estimate (--method edge|mi, --refine): each sequence "
                   f"split into balanced windows of at most this many consecutive frames (default "
                   f"{DEFAULT_WINDOW})")
    p.add_argument("--swap-images", action="store_true",
                   help="with --method cascade: run the protocol a second time with each frame's camera image "
                   "swapped for another frame's of the same sequence, and report per axis how much worse the "
                   "final estimate gets (no change: that error does not come from the camera); twice the time")
    p.add_argument("--out", type=Path, help="results JSON (plots go next to it, in <name>_plots/)")
    p.add_argument("--plots-dir", type=Path, help="folder for the plots (default: next to --out); the fig*_ and "
                   "overlay_ plots of an earlier evaluation there are replaced, other files are kept")
    p.add_argument("--tracking-uri", default=DEFAULT_TRACKING_URI,
                   help=f"MLflow tracking URI (default {DEFAULT_TRACKING_URI})")
    p.add_argument("--experiment", default=DEFAULT_EXPERIMENT,
                   help=f"MLflow experiment (default {DEFAULT_EXPERIMENT})")
    p.add_argument("--run-name", help="MLflow run name")
    p.add_argument("--parent-run-id", help="make the MLflow run a child of this run")
    p.add_argument("--no-mlflow", action="store_true", help="do not log to MLflow")
    p.add_argument("--device", default="cpu",
                   help="cpu, cuda, cuda:N or auto (default cpu); the baselines score candidates there")
    p.add_argument("--batch-size", type=int, help="frames per cascade batch (--method cascade; default 16)")
    add_threads_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _filter_method(args: argparse.Namespace) -> str | None:
    """The cascade's --filter: median unless given, None for "none"."""
    return None if args.filter == "none" else args.filter or "median"


def _check_method_args(args: argparse.Namespace) -> None:
    """The option combinations that only one kind of --method takes, before anything is loaded."""
    if args.method == "cascade":
        if args.cascade is None:
            raise ValueError("--cascade FILE is required with --method cascade (the default)")
        _check_refine(args.refine, _filter_method(args))
        if args.window is not None and args.refine is None:
            raise ValueError("--window sets the frames of a baseline's or a refinement's joint estimate: it needs "
                             "--method edge|mi or --refine edge")
    else:
        for flag, value, why in (
                ("--cascade", args.cascade, "names the cascade of --method cascade"),
                ("--refine", args.refine, "refines a cascade's estimates"),
                ("--swap-images", args.swap_images or None, "re-runs a cascade with swapped images"),
                ("--batch-size", args.batch_size, "sets the frames of a cascade's batch"),
                ("--filter", args.filter, "is the cascade's; a baseline's filtered row is its joint estimate "
                                          "over each --window")):
            if value is not None:
                raise ValueError(f"{flag} {why}: it needs --method cascade, not --method {args.method}")
    args.window = DEFAULT_WINDOW if args.window is None else args.window
    args.batch_size = 16 if args.batch_size is None else args.batch_size
    _check_window(args.window)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    tracking_uri = None if args.no_mlflow else args.tracking_uri
    try:
        _check_method_args(args)
        set_threads(args.threads)
        # before the protocol runs: a bad --out found after an hour of evaluation loses the hour
        if args.out is not None:
            check_output_path(args.out, "--out", folder=False)
        plots_dir = args.plots_dir or (default_plots_dir(args.out) if args.out else None)
        if plots_dir is not None:
            check_output_path(plots_dir, "--plots-dir" if args.plots_dir else "--out's plots folder", folder=True)
        if tracking_uri:
            check_tracking_uri(tracking_uri, experiment=args.experiment, parent_run_id=args.parent_run_id)
        if args.method == "cascade":
            cascade = Cascade.from_yaml(args.cascade, device=resolve_device(args.device), tracking_uri=tracking_uri)
            results = evaluate(cascade, args.cascade, args.data, args.perturbations, args.passes,
                               _filter_method(args), args.batch_size,
                               args.out, args.plots_dir, tracking_uri, args.experiment, args.run_name,
                               args.parent_run_id, progress=not args.quiet, refine=args.refine,
                               window=args.window, swap_images=args.swap_images)
        else:
            results = evaluate_baseline(args.method, args.data, args.perturbations, args.passes, args.window,
                                        device=resolve_device(args.device), out=args.out,
                                        plots_dir=args.plots_dir, tracking_uri=tracking_uri,
                                        experiment=args.experiment, run_name=args.run_name,
                                        parent_run_id=args.parent_run_id, progress=not args.quiet)
    except (CascadeError, DataError, ValueError, OSError) as err:
        say_error("evaluate", err)
        return 2
    except TrackingError as err:
        say_error("evaluate", err)
        return 1
    final = results["stages"][-1]["filtered" if results["filter"] else "single"]
    # both measures: the geodesic angle / translation norm, and the paper's mean of the per-axis errors (about
    # half of it), which alone compares with its 0.28° / 6 cm
    axes = (f"; {final['rotation_axis_mean_deg']:.3f}° / {100 * final['translation_axis_mean_m']:.2f} cm mean of the "
            "per-axis errors (the paper's measure)") if "rotation_axis_mean_deg" in final else ""
    print(f"final ({'filtered' if results['filter'] else 'single-shot'}): {final['angle_deg_mean']:.3f}° / "
          f"{100 * final['translation_m_mean']:.2f} cm mean geodesic angle / translation norm{axes}")
    if args.out:
        print(f"results: {args.out}")
    if "mlflow" in results:
        uri = results["mlflow"]["tracking_uri"]
        print(f"MLflow run {results['mlflow']['run_id']} in {redact(uri)} "
              f"(experiment {results['mlflow']['experiment']}); {ui_hint(uri)}")
    if not all(math.isfinite(v) for v in (final["angle_deg_mean"], final["translation_m_mean"])):
        return 1
    return 0
