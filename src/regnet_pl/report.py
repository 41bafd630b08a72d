"""What ``regnet evaluate`` shows of its results: rich tables, the plots of :mod:`regnet_pl.plots`, one MLflow run."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.table import Table
from torch import Tensor

from regnet_pl import plots
from regnet_pl.ablation import dead_streams
from regnet_pl.data.files import atomic_write_text
from regnet_pl.filtering import estimated_decalibrations
from regnet_pl.geometry import pose_error, se3_inverse, se3_to_params
from regnet_pl.models.nin import STREAMS
from regnet_pl.protocol import ProtocolRun, signed_errors
from regnet_pl.tracking import new_run

__all__ = ["label", "log_to_mlflow", "make_plots", "print_camera_dependence", "print_tables"]


def print_tables(results: dict[str, Any], console: Console | None = None) -> None:
    """The per-stage tables (single-shot, and filtered when there is a filter) with rich."""
    console = console or Console()
    if not console.is_terminal:
        console = Console(width=150)  # logs and pipes: no terminal width to fit, keep the columns readable
    modes = [("single", "single-shot")]
    if results["filter"] == "joint":
        modes.append(("filtered", f"joint estimate over windows of <= {results['baseline']['window']} frames"))
    elif results["filter"]:
        modes.append(("filtered", f"temporally filtered ({results['filter']} over each sequence)"))
    for mode, title in modes:
        n = results["stages"][0][mode]["count"]
        table = Table(title=f"{label(results)}: {title}, {n} estimates, "
                            f"{results['perturbations']['passes']} passes")
        for col in ("stage", "name", "angle° mean", "median", "trans cm mean", "median",
                    "roll/pitch/yaw° mean", "x/y/z cm mean", "<1°&2.5cm", "<2°&5cm", "ms/frame"):
            table.add_column(col, justify="left" if col in ("stage", "name") else "right")
        last = results["stages"][-1]["index"]
        joint_ms = results["time"]["baseline_joint_ms_per_frame"]
        for st in results["stages"]:
            m = st[mode]
            # a baseline's (or refinement's) filtered row is its joint estimate, which has its own cost
            ms = joint_ms if mode == "filtered" and joint_ms is not None and st["index"] == last else (
                st["time_ms_per_frame"])
            table.add_row(
                str(st["index"]), st["name"], f"{m['angle_deg_mean']:.3f}", f"{m['angle_deg_median']:.3f}",
                f"{100 * m['translation_m_mean']:.2f}", f"{100 * m['translation_m_median']:.2f}",
                "/".join(f"{m[f'{a}_deg_mean']:.2f}" for a in ("roll", "pitch", "yaw")),
                "/".join(f"{100 * m[f'{a}_m_mean']:.1f}" for a in "xyz"),
                f"{100 * m['success_1deg_2.5cm']:.1f}%", f"{100 * m['success_2deg_5cm']:.1f}%",
                f"{ms:.2f}" if st["index"] else "",
            )
        console.print(table)
    mode = modes[-1][0]
    final = results["stages"][-1][mode]
    if final is not None and "x_m_bias" in final:  # results files before format 5 have no bias
        # a bias as large as the mean error is an offset of the whole cascade, which no filter removes
        console.print(f"final stage, {mode}: bias (mean signed error) roll/pitch/yaw "
                      + "/".join(f"{final[f'{a}_deg_bias']:+.3f}" for a in ("roll", "pitch", "yaw")) + "°, x/y/z "
                      + "/".join(f"{100 * final[f'{a}_m_bias']:+.1f}" for a in "xyz") + " cm")
    if final is not None and "rotation_axis_mean_deg" in final:  # format 6 on
        # the table's angle and norm columns are geodesic; the paper reports the mean of the per-axis errors
        perturbed = results.get("perturbations", {})
        # the paper's number is a comparison only for its protocol's draws (up to ±20° / ±1.5 m per axis)
        wide = 10 < perturbed.get("max_abs_rotation_deg", 0) <= 20.2 and \
            1.0 < perturbed.get("max_abs_translation_m", 0) <= 1.52
        paper = " (the paper: 0.28° / 6 cm on KITTI 2011_09_30 drive 0028 from ±20° / ±1.5 m)" if wide else ""
        console.print(f"final stage, {mode}: the paper's measure (mean of the per-axis errors) "
                      f"{final['rotation_axis_mean_deg']:.3f}° / {100 * final['translation_axis_mean_m']:.2f} cm"
                      + paper)
    kept = (results.get("baseline") or {}).get("kept_start")
    if kept and any(kept.values()):
        # an estimate that found nothing to improve reads as a result in the table
        console.print(f"{results['baseline']['method']} kept the start (found nothing better) of "
                      + ", ".join(f"{n} {mode}" for mode, n in kept.items()) + " estimates")
    if results.get("image_swap"):
        print_camera_dependence(results, console)
    for stream, stages in dead_streams(results.get("live_channels") or []).items():
        what = "camera image" if stream == "rgb" else "depth image"
        console.print(f"[bold red]dead {stream} stream[/] in stage {', '.join(stages)}: no channel of its last "
                      f"block fires on any of these frames, so the estimates there do not depend on the {what} "
                      f"(see `val/{stream}_live_channels`)")


def print_camera_dependence(results: dict[str, Any], console: Console) -> None:
    """The final cascade stage's mean errors with each frame's own image and with another frame's."""
    dependence = results["image_swap"]["camera_dependence"]
    mode = "filtered" if dependence["filtered"] is not None else "single"
    stage = f"`{results['image_swap']['stages'][-1]['name']}`"
    if results.get("refine"):  # the refinement is not re-run on the swapped images
        stage += f", before refine_{results['refine']['method']}"
    table = Table(title=f"{label(results)}: camera dependence, {mode} mean errors of the last cascade stage "
                        f"({stage}) with each frame's own image and with another frame's (swapped / own = 1: "
                        "camera unused)")
    for col in ("error", "own image", "swapped image", "swapped / own"):
        table.add_column(col, justify="left" if col == "error" else "right")
    for component, row in dependence[mode].items():
        cm = component.endswith("_m")
        fmt = (lambda v: f"{100 * v:.2f} cm") if cm else (lambda v: f"{v:.3f}°")  # noqa: E731
        name = component.removesuffix("_m").removesuffix("_deg")
        table.add_row(name, fmt(row["own"]), fmt(row["swapped"]),
                      "" if row["ratio"] is None else f"{row['ratio']:.3f}")
    console.print(table)


def label(results: dict[str, Any]) -> str:
    """What was evaluated, for titles: the cascade's name (+ refine stage) or the baseline method."""
    if results["cascade"] is None:
        return results["method"]
    refine = results["refine"]
    return results["cascade"]["name"] + (f" + refine {refine['method']}" if refine else "")


def make_plots(run: ProtocolRun, filtered: tuple[Tensor, Tensor] | None, out_dir: Path,
               min_depth: float) -> list[Path]:
    """The evaluation's figures (see :mod:`regnet_pl.plots`) into ``out_dir``; ``filtered`` as for
    :func:`summarize`; overlays leave out points closer than ``min_depth`` metres."""
    files = []
    init = pose_error(run.single_expert_init, run.single_expert_gt)
    errors = {name: {k: v.numpy() for k, v in pose_error(T, run.single_expert_gt).items()}
              for name, T in run.single_expert.items()}
    files.append(plots.plot_error_vs_magnitude({k: v.numpy() for k, v in init.items()}, errors,
                                               out_dir / "fig5_error_vs_initial_decalibration.png"))
    if filtered is not None:
        filtered, gts = filtered
        P, Q = filtered.shape[:2]
        signed = signed_errors(filtered[:, :, -1].reshape(-1, 4, 4),
                                gts.unsqueeze(0).expand(P, Q, 4, 4).reshape(-1, 4, 4))
        files.append(plots.plot_filtered_boxplots(
            signed, out_dir / "fig7_filtered_errors.png",
            f"Filtered errors after {len(run.stages)} stage(s), {P} passes × {Q} estimates"))
        idx = (run.sequence == 0).nonzero().squeeze(1)
        H_init = run.T[0, idx[0], 0]
        phi_hat = estimated_decalibrations(run.T[0, idx, -1], H_init)
        as_deg = lambda p: torch.cat([torch.rad2deg(p[..., :3]), p[..., 3:]], -1).numpy()  # noqa: E731
        files.append(plots.plot_sequence_distribution(
            as_deg(se3_to_params(phi_hat)), as_deg(se3_to_params(run.phis[0])),
            as_deg(se3_to_params(se3_inverse(filtered[0, 0, -1]) @ H_init)),
            out_dir / "fig7_pass0_estimates.png", f"Pass 0: estimated decalibrations over {len(idx)} frames"))
    for i, frame in run.overlay_frames:
        stages = [run.T[0, i, k].numpy() for k in range(run.T.shape[2])] + [run.T_gt[i].numpy()]
        err = pose_error(run.T[0, i], run.T_gt[i].expand(run.T.shape[2], 4, 4))
        labels = [f"{'initial' if k == 0 else f'stage {k} ' + run.stages[k - 1][0]}: "
                  f"{err['angle_deg'][k]:.2f} deg, {100 * err['translation_m'][k]:.1f} cm"
                  for k in range(run.T.shape[2])] + ["ground truth"]
        safe = frame.frame_id.replace("/", "_")
        files.append(plots.draw_overlays(frame.image, frame.points, frame.K, stages, labels,
                                         out_dir / f"overlay_{safe}.png", min_depth=min_depth))
    return files


def log_to_mlflow(results: dict[str, Any], files: Sequence[Path], inputs: Sequence[Path], tracking_uri: str,
                  experiment: str, run_name: str | None = None, parent_run_id: str | None = None,
                  results_json: Path | None = None) -> str:
    """One MLflow run holding the metrics (step = stage index), params, inputs and plots; → its run id.
    ``results_json``: where to write ``results`` (with ``results["mlflow"]["run_id"]`` this run's) as the run's
    artifact ``results.json``."""
    from mlflow import MlflowClient
    from mlflow.entities import Metric, Param

    client = MlflowClient(tracking_uri)
    tags = {"regnet.kind": "evaluation"}
    if parent_run_id:
        tags["mlflow.parentRunId"] = parent_run_id
    experts = results["cascade"]["experts"] if results["cascade"] is not None else []
    # the representations compared in one experiment: in the run's name and params (all `regnet experts`
    # cascades are named "offline")
    representations = list(dict.fromkeys(str(e.get("representation")) for e in experts))
    name = f"evaluate {label(results)}" + (f" {'/'.join(representations)}" if representations else "")
    run_id = new_run(client, experiment, run_name or name, tags)
    try:
        params: dict[str, Any] = {"method": results["method"]}
        if results["cascade"] is not None:
            params |= {
                "cascade.file": results["cascade"]["file"], "cascade.name": results["cascade"]["name"],
                "cascade.experts": ", ".join(e["source"] for e in experts),
                "cascade.sha256": results["cascade"].get("sha256"),
                # the YAML's hash does not change with the weights of the checkpoints it names
                "cascade.checkpoints_sha256": ", ".join(str(e.get("sha256")) for e in experts),
                "cascade.fit_run_ids": ", ".join(str(e.get("fit_run_id")) for e in experts),
                "cascade.representation": ", ".join(representations),
                # euler_range divides the angles by the range and never uses f: "unused", not a value to compare
                "cascade.f": ", ".join(sorted({"unused" if e.get("representation") == "euler_range" else f"{e['f']:g}"
                                               for e in experts if e.get("f") is not None})),
                "cascade.ranges": ", ".join(f"{e['max_rotation_deg']:g}deg_{e['max_translation_m']:g}m"
                                            for e in experts if e.get("max_rotation_deg") is not None),
                "cascade.stages": len(experts)}
        for key in ("baseline", "refine"):
            if results[key] is not None:
                params |= {f"{key}.method": results[key]["method"], f"{key}.window": results[key]["window"],
                           f"{key}.search": json.dumps(results[key]["search"])}
        params |= {
            "perturbations.file": results["perturbations"]["file"],
            "perturbations.sha256": results["perturbations"]["sha256"],
            "perturbations.passes": results["perturbations"]["passes"], "filter": results["filter"] or "none",
            "device": results["device"], "batch_size": results["batch_size"],
            "data.sequences": ", ".join(s["name"] for s in results["data"]["sequences"]),
            "data.folders": ", ".join(s.get("folder", "") for s in results["data"]["sequences"]),
            "data.frames": results["data"]["frames"],
        }
        client.log_batch(run_id, params=[Param(k, str(v)) for k, v in params.items()])
        now = int(time.time() * 1000)
        metrics = []
        for st in results["stages"]:
            if st["index"] > 0:  # stage 0 is H_init: no network ran, and a 0.0 read as a free stage
                metrics.append(Metric("eval/time_ms_per_frame", st["time_ms_per_frame"], now, st["index"]))
            for mode in ("single", "filtered"):
                for key, value in (st[mode] or {}).items():
                    if key != "count":
                        metrics.append(Metric(f"eval/{mode}/{key}", value, now, st["index"]))
        # comparable across methods, unlike the last stage's own time_ms_per_frame: the whole cascade's, and a
        # baseline's preparation and joint estimates (its filtered row's cost)
        metrics += [Metric(f"eval/{key}", value, now, 0) for key, value in results["time"].items()
                    if key.endswith("_ms_per_frame") and value is not None]
        kept = (results.get("baseline") or {}).get("kept_start") or {}
        metrics += [Metric(f"eval/baseline_kept_start/{mode}", n, now, 0) for mode, n in kept.items()]
        for e in results.get("live_channels") or []:
            for stream in STREAMS:
                metrics.append(Metric(f"eval/{stream}_live_channels", e[stream], now, e["stage"]))
        for st in (results.get("image_swap") or {}).get("stages", []):
            for mode in ("single", "filtered"):
                for key, value in (st[mode] or {}).items():
                    if key != "count":
                        metrics.append(Metric(f"eval/swapped_images/{mode}/{key}", value, now, st["index"]))
        for i in range(0, len(metrics), 1000):
            client.log_batch(run_id, metrics=metrics[i:i + 1000])
        for path in inputs:
            client.log_artifact(run_id, str(path), "inputs")
        for path in files:
            client.log_artifact(run_id, str(path), "plots" if path.suffix == ".png" else None)
        if results_json is not None:  # the artifact says which run it is, as the --out file does
            results.setdefault("mlflow", {})["run_id"] = run_id
            atomic_write_text(results_json, json.dumps(results, indent=2) + "\n")
            client.log_artifact(run_id, str(results_json))
    except BaseException:
        client.set_terminated(run_id, "FAILED")
        raise
    client.set_terminated(run_id)
    return run_id


