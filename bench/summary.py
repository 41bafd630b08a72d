"""Collect bench/results/*.json into bench/results/SUMMARY.md (the page the README links to).

    .venv/bin/python bench/summary.py

Each benchmark writes its own JSON with the machine it ran on; this page shows the headline numbers and
where each came from. Benchmarks with no result yet are listed at the end, with the command that makes one.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _ms(x: float) -> str:
    return f"{x:.2f} ms"


def projection(d: dict) -> list[str]:
    s = d["single_frame"]
    return [f"projection + densify of a real 114k-point KITTI frame, one core: {_ms(s['regnet_pl']['median_ms'])} "
            f"(in place {_ms(s['regnet_pl_densify_in_place']['median_ms'])}) vs naive NumPy "
            f"{_ms(s['naive_numpy']['median_ms'])}: {s['speedup_median']:.2f}× "
            f"({s['speedup_median_densify_in_place']:.2f}× in place); targets {d['targets']} met: {d['meets_targets']}"]


def model(d: dict) -> list[str]:
    out = []
    for name, c in d["configs"].items():
        out.append(f"{name} {c['input_size_hw'][0]}×{c['input_size_hw'][1]} width {c['width']}: "
                   f"{c['forward_flops_batch1'] / 1e9:.2f} GFLOP/forward, {_ms(c['forward_batch1']['median_ms'])} "
                   f"(batch 1), {c['forward_batch1_best_fraction_of_matmul']:.0%} of the measured fp32 matmul rate "
                   f"({c['matmul_2048_fp32_gflops']:.0f} GFLOP/s; goal ≥ 50 % at full size); training "
                   f"{c['train_samples_per_s']:.1f} samples/s at batch {c['batch']}; peak RSS inference "
                   f"{c['peak_rss_inference_mib']:.0f} MiB, training {c['peak_rss_training_mib']:.0f} MiB")
    return out


def cascade(d: dict) -> list[str]:
    out = []
    for name, c in d["configs"].items():
        h, w = c["network_input_hw"]
        for batch, b in c["batches"].items():
            out.append(f"{name} ({h}×{w}, batch {batch}): 5-expert cascade {_ms(b['cascade_ms_per_frame'])} per "
                       f"frame against 5 × {_ms(b['forward_ms_per_frame_per_expert'])} for the forwards alone: "
                       f"re-projection overhead {b['reprojection_overhead']:.0%} (goal < 10 %)")
    return out


def baselines(d: dict) -> list[str]:
    out = []
    for c in d["cases"]:
        s = c["summary"]
        out.append(f"{c['method']} / {c['data']} / {c['range']} ({c['mode']}, {c['frames']} frames, "
                   f"{len(c['passes'])} passes): {s['initial_angle_deg_mean']:.2f}° / "
                   f"{100 * s['initial_translation_m_mean']:.1f} cm → {s['final_angle_deg_mean']:.2f}° / "
                   f"{100 * s['final_translation_m_mean']:.1f} cm (angle / norm, mean); "
                   f"{s['seconds_mean']:.1f} s per estimate on one core")
    return out


def synthetic(d: dict) -> list[str]:
    f = d["frames_per_s"]
    return [f"synthetic frames (1242×375 image + scan, written) per core: median {f['median']:.2f}/s, best "
            f"{f['best']:.2f}/s, end to end {f['end_to_end_generate']:.2f}/s; "
            f"{d['points_per_scan']['median']:.0f} points per scan (target ≥ {d['target_frames_per_s']}/s)"]


def datamodule(d: dict) -> list[str]:
    return [f"DataModule, one worker, {r['input_size'][0]}×{r['input_size'][1]}, cache={r['cache_frames']}"
            f"{', photometric jitter ' + format(r['photometric'], 'g') if r.get('photometric') else ''}: "
            f"{r['samples_per_s_per_worker']:.0f} samples/s → {r['workers_for_300_per_s']} workers for 300 samples/s"
            for r in d["rows"]]


def _training_seed(seeds: dict) -> str:
    """``, training seed 1, draw seed 0``; per expert where they differ. Older results hold one int (always 0)
    and no draw seeds."""
    out = ""
    for key, what in (("training", "training seed"), ("draws", "draw seed")):
        value = seeds.get(key)
        if value == {}:
            continue
        if isinstance(value, dict):
            # None: the expert's config.yaml sets no integer seed (unset, or `true` for a random one)
            value = {k: "unset" if v is None else v for k, v in value.items()}
            distinct = set(value.values())
            value = distinct.pop() if len(distinct) == 1 else ", ".join(f"{k} {v}" for k, v in value.items())
        out += "" if value is None else f", {what} {value}"
    return out


def accuracy(d: dict) -> list[str]:
    b = d["budget"]
    wall = b.get("wall_s_synthetic_training_and_paper_protocol")
    config = f"conf/{Path(d['config']).name}" if d.get("config") else "conf/bench_accuracy.yaml"
    out = [f"budget {b['fraction']:g} × {config}: {b['total_steps']} steps "
           f"({', '.join(f'{k} {v}' for k, v in b['steps'].items())})" + _training_seed(b.get("seeds") or {})
           + (f", {wall / 60:.0f} min for data + training + the paper protocol" if wall else "")
           + (", resumed after an interruption (its training time is not recorded)" if b.get("resumed") else "")
           + f"; paper {d['paper']['rotation_axis_mean_deg']}° / {d['paper']['translation_axis_mean_cm']} cm "
           f"(means of the per-axis errors), met: {d['target_met']}"]
    for key, e in d["evaluations"].items():
        parts = []
        for mode in ("single", "filtered"):
            if mode in e:
                i, f = e[mode]["initial"], e[mode]["final"]
                parts.append(f"{mode} {f['rotation_axis_mean_deg']:.2f}° / {f['translation_axis_mean_cm']:.1f} cm "
                             f"per axis (angle / norm {i['angle_deg_mean']:.2f}° / {i['translation_cm_mean']:.1f} cm → "
                             f"{f['angle_deg_mean']:.2f}° / {f['translation_cm_mean']:.1f} cm)")
        for mode, label in (("single", "single-shot"), ("filtered", "filtered")):
            dep = (e.get("camera_dependence") or {}).get(mode)
            if dep:
                parts.append(f"another frame's image / own, per axis, {label}: " + ", ".join(
                    f"{c.rsplit('_', 1)[0]} {r:.3f}" for c, r in dep.items() if r is not None
                    and c in ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")))
        if e.get("live_channels"):
            parts.append("live RGB / depth channels per stage: " + ", ".join(
                f"{name} {v['rgb']:.0%} / {v['depth']:.0%}" for name, v in e["live_channels"].items()))
        out.append(f"{key} ({e['passes']} passes × {e['frames']} frames): " + "; ".join(parts))
    return out


def gpu(d: dict) -> list[str]:
    fwd = ", ".join(f"{m} {r['median_ms']:.3f} ms" if "median_ms" in r
                    else f"{m} {'failed' if 'failed' in r else 'skipped'}" for m, r in d["forward_batch1"].items())
    t, c, g = d["throughput"], d["cascade"], d["goals"]
    train = ", ".join(f"{k} {r['steps_per_s']:.1f} steps/s" for k, r in d["training"].items()
                      if isinstance(r, dict) and "steps_per_s" in r)
    return [f"{d['size']} {d['input_size_hw'][1]}×{d['input_size_hw'][0]} on {d['device']}, batch 1: {fwd} "
            f"(paper: {d['paper_ms_per_network']} ms on a TITAN X; best {g['best_forward_mode']}, "
            f"< 1 ms: {g['forward_under_1ms']})",
            f"batch {t['batch']} ({t['mode']}): {t['frames_per_s']:.0f} frames/s; training: {train}",
            f"cascade (5 experts + re-projection): {c['cascade']['median_ms']:.2f} ms per frame "
            f"(< 5 ms: {g['cascade_under_5ms']}), re-projection {100 * c['reprojection_overhead']:.0f} %"]


def alignment(d: dict) -> list[str]:
    def tally(t: dict) -> str:
        return "; ".join(f"{v}: " + ", ".join(f"{n} {what}" for what, n in outcomes.items())
                         for v, outcomes in t.items())
    out = [f"the alignment check of regnet calibrate on the KITTI sample ({d['frames']} frames), cascade "
           f"{d['cascade']}: verdict → what happened to the error (rotation, translation)"]
    out += [f"{name} ({len(r['cases'])} starts): {tally(r['tally'])}" for name, r in d["cascade_runs"].items()]
    out += [f"{name}, no cascade ({len(r['cases'])}): {tally(r['tally'])}" for name, r in d["controls"].items()]
    return out


def photometric(d: dict) -> list[str]:
    def cm(e: dict) -> str:
        return f"{e['angle_deg']:.2f}° / {100 * e['translation_m']:.1f} cm"
    rng = d["range"]
    out = [f"{d['passes']} starts in ±{rng['rotation_deg']:g}° / ±{rng['translation_m']:g} m and the folder's own "
           f"calibration, under photometric changes of the images: the estimate's error (angle / norm) and its shift "
           f"from the estimate on the recorded images; floor: the shift under {d['floor']} (of 255), and with a "
           f"{d['flat']} image instead of the camera's"]
    for drive, entry in d["drives"].items():
        for name, c in entry["cascades"].items():
            v = c["variants"]
            worst = max((x for x in d["variants"] if x not in (d["floor"], d["flat"])),
                        key=lambda x: v[x]["shift_from_recorded"]["translation_m"])
            out.append(f"{drive} ({entry['frames']} frames), {name}: recorded {cm(v['recorded']['error'])}; floor "
                       f"{cm(c['floor'])}; mean shift under a change {cm(c['mean_shift'])}, largest {worst}: "
                       f"{cm(v[worst]['shift_from_recorded'])}; {d['flat']} image {cm(c['flat'])}")
    return out


def lidar(d: dict) -> list[str]:
    def cm(e: dict) -> str:
        return f"{e['angle_deg']:.2f}° / {100 * e['translation_m']:.1f} cm"
    rng, drives = d["range"], d["drives"]
    out = [f"{d['passes']} starts in ±{rng['rotation_deg']:g}° / ±{rng['translation_m']:g} m and the drives' own "
           f"calibration, on {drives['count']} held-out drives of {drives['frames']} frames per condition (LiDAR "
           f"layout, traffic): the estimate's error (angle / norm), the signed error of the camera's position along "
           f"the LiDAR's x (forward), and the shift from the estimate under the data sheet's layout on the same "
           f"streets and images"]
    for name, c in d["cascades"].items():
        parts = [f"{condition} {cm(row['error'])}, x {100 * row['camera_position_error_m']['x']:+.1f} cm"
                 + (f", shift {cm(row['shift'])}" if row.get("shift") else "")
                 for condition, row in c["conditions"].items()]
        out.append(f"{name}: " + "; ".join(parts))
    return out


def generic(d: dict) -> list[str]:
    return [f"{k}: {v}" for k, v in d.items() if isinstance(v, int | float | str | bool) and k != "machine"][:12]


FORMATS: dict[str, Callable[[dict], list[str]]] = {
    "projection": projection, "model": model, "synthetic": synthetic, "datamodule": datamodule,
    "accuracy": accuracy, "gpu": gpu, "cascade": cascade, "baselines": baselines, "alignment": alignment,
    "photometric": photometric, "lidar": lidar,
}

# the command that writes each kind of result, for the list of those not run yet
COMMANDS = {**{k: "`make bench`" for k in ("projection", "model", "synthetic", "datamodule", "cascade")},
            "accuracy": "`make bench-accuracy`", "gpu": "`make bench-gpu` on a CUDA device",
            "baselines": "`bench/bench_baselines.py`", "alignment": "`make bench-alignment`",
            "photometric": "`make bench-photometric`", "lidar": "`make bench-lidar`"}


def kind(stem: str) -> str:
    """The formatter's key of a result file: ``accuracy_fscaled_budget0.5`` → ``accuracy``."""
    return stem.split("_")[0]


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(
        description="Collect bench/results/*.json into bench/results/SUMMARY.md and print it."
    ).parse_args(argv)
    lines = ["# Benchmark results", "",
             "Written by `bench/summary.py` from `bench/results/*.json` (`make bench`). Absolute times depend on",
             "the machine named with each result; ratios were measured side by side in one run.", ""]
    results = [p for p in sorted(RESULTS.glob("*.json")) if not p.stem.endswith("_quick")]
    for path in results:
        data = json.loads(path.read_text())
        m = data.get("machine", {})
        gpu_name = f", GPU {m['cuda']}" if m.get("cuda") else ""
        lines += [f"## {path.stem}", "",
                  f"machine: {m.get('cpu_model', '?')}{gpu_name}, torch {m.get('torch', '?')}, threads "
                  f"{m.get('torch_threads', '?')}, load {m.get('load_average', '?')}", ""]
        try:
            rows = FORMATS.get(kind(path.stem), generic)(data)
        except (KeyError, TypeError) as err:
            rows = [f"(unexpected layout: {err!r})", *generic(data)]
        lines += [f"- {r}" for r in rows] + [""]
    missing = sorted(set(FORMATS) - {kind(p.stem) for p in results})
    if missing:
        lines += ["## Not run yet", "", *(f"- {k}: no result; {COMMANDS[k]} writes one" for k in missing), ""]
    out = RESULTS / "SUMMARY.md"
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    tmp.replace(out)
    print(out.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
