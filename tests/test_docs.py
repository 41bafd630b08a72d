"""The user documentation against the code: every ``regnet`` command line in the docs' console and shell blocks
parses with the command's own options, and the defaults the docs state are the code's."""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import yaml

from regnet_pl.cli import LIGHTNING_SUBCOMMANDS, TOOLS

REPO_ROOT = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/own_rig.md", "docs/calibrate.md", "docs/pretrained.md")


def documented_commands(text: str) -> list[str]:
    """The ``regnet`` command lines of a Markdown text's fenced blocks: a console block's ``$ regnet …`` lines and
    a shell block's ``regnet …`` lines, continuation lines joined."""
    commands = []
    for language, block in re.findall(r"^```(console|bash|sh|shell)\n(.*?)^```", text, re.S | re.M):
        # a console block's other lines are output, which may begin with the program's name too
        prompt = "$ regnet " if language == "console" else "regnet "
        for line in block.replace("\\\n", " ").splitlines():
            if line.strip().startswith(prompt):
                commands.append(line.strip().removeprefix("$ "))
    return commands


def _cases() -> list[tuple[str, str]]:
    # "--config ..." stands for the configs of the line before: a template, not a command line
    return [(doc, line) for doc in DOCS for line in documented_commands((REPO_ROOT / doc).read_text())
            if " ... " not in line]


class _Parsed(Exception):
    def __init__(self, namespace: argparse.Namespace) -> None:
        self.namespace = namespace


def parse_only(command: str, monkeypatch: pytest.MonkeyPatch) -> argparse.Namespace:
    """``command``'s options as its tool parses them, the tool stopped before it does anything."""
    argv = shlex.split(command, comments=True)[1:]
    module, function = TOOLS[argv[0]][0].split(":")
    parse = argparse.ArgumentParser.parse_args

    def stop(self: argparse.ArgumentParser, args: list[str] | None = None, namespace: object = None) -> object:
        raise _Parsed(parse(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", stop)
    with pytest.raises(_Parsed) as parsed:
        getattr(importlib.import_module(module), function)(argv[1:])
    return parsed.value.namespace


def test_the_docs_show_commands_of_every_tool_they_document() -> None:
    """The extraction below is what the next test runs on: an empty list would pass it vacuously."""
    tools = {shlex.split(line, comments=True)[1] for _, line in _cases()}
    assert {"check", "pair", "bag", "synth", "calibrate", "monitor", "export", "pretrain-rgb"} <= tools


@pytest.mark.parametrize(("doc", "command"), _cases())
def test_documented_command_lines_parse(doc: str, command: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A documented flag the command does not take (or spells otherwise), or a wrong number of values, ends the
    parse with SystemExit: the line fails as written. Each flag is also one of the tool's own, spelt out: argparse
    would take an abbreviation, which a later option could make ambiguous."""
    argv = shlex.split(command, comments=True)
    if argv[1] in LIGHTNING_SUBCOMMANDS:
        # LightningCLI's own parser, with the docs' config files: --print_config stops it after the parse
        from regnet_pl.training import run_lightning_cli

        monkeypatch.chdir(REPO_ROOT)
        with pytest.raises(SystemExit) as stop:
            run_lightning_cli([*argv[1:], "--print_config"])
        assert stop.value.code in (0, None)
        return
    own = argv[: argv.index("--")] if "--" in argv else argv
    assert {a.partition("=")[0] for a in own if a.startswith("--")} <= tool_options(argv[1])
    parse_only(command, monkeypatch)


def _defaults(command: str, monkeypatch: pytest.MonkeyPatch) -> dict[str, object]:
    return vars(parse_only(command, monkeypatch))


def test_calibrate_defaults_are_the_documented_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/calibrate.md: median filter, batches of 8, 20 check frames, 500 points, 3.5 robust σ, every frame, cpu;
    the default --out is runs/calibrate/<data name> (None here: chosen once the data's name is known)."""
    args = _defaults("regnet calibrate --cascade c.yaml --data d", monkeypatch)
    assert {k: args[k] for k in ("filter", "batch_size", "check_frames", "min_points", "outlier_sigma",
                                 "frames_step", "max_frames", "device", "overlays", "out", "strict")} == {
        "filter": "median", "batch_size": 8, "check_frames": 20, "min_points": 500, "outlier_sigma": 3.5,
        "frames_step": 1, "max_frames": None, "device": "cpu", "overlays": 3, "out": None, "strict": False}


def test_monitor_defaults_are_the_documented_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/calibrate.md: a moving average over 20 frames, 0.5° / 5 cm, warm-up = the window (None: resolved to
    --window), hysteresis 0.8, 5 cross-check frames, one line per frame, 500 points."""
    args = _defaults("regnet monitor --cascade c.yaml --data d", monkeypatch)
    assert {k: args[k] for k in ("window", "filter", "tolerance_deg", "tolerance_m", "warmup", "clear_fraction",
                                 "check_frames", "every", "min_points", "csv")} == {
        "window": 20, "filter": "mean", "tolerance_deg": 0.5, "tolerance_m": 0.05, "warmup": None,
        "clear_fraction": 0.8, "check_frames": 5, "every": 1, "min_points": 500, "csv": None}


def test_pair_and_bag_defaults_are_the_documented_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/own_rig.md: pairs within 0.05 s (half a 10 Hz sweep), names read as seconds, the scans' as the
    images'; the bag by its header stamps, every pair, all of them."""
    pair = _defaults("regnet pair DIR", monkeypatch)
    assert (pair["max_offset"], pair["stamps"], pair["point_stamps"]) == (0.05, "seconds", None)
    bag = _defaults("regnet bag rec.bag --out my_rig", monkeypatch)
    assert (bag["max_offset"], bag["stamps"], bag["every"], bag["max_frames"]) == (0.05, "header", 1, None)


def test_check_draws_three_overlays_spread_over_the_sequence_by_default(kitti_sample_root: Path,
                                                                        tmp_path: Path) -> None:
    """docs/own_rig.md: ``--overlays DIR`` draws ``--overlay-frames`` images (default 3, spread over the sequence),
    one ``DIR/<frame id>.png`` each, the id's ``/`` as ``_``."""
    from regnet_pl.data.rig import main

    drive = kitti_sample_root / "2011_09_26" / "2011_09_26_drive_unknown_sync"
    assert main([str(drive), "--overlays", str(tmp_path / "ov")]) == 0
    # 10 frames: the first, the last and one between
    pngs = sorted(p.name for p in (tmp_path / "ov").iterdir())
    assert len(pngs) == 3 and pngs[0] == "2011_09_26_drive_unknown_0000000000.png"
    assert pngs[-1] == "2011_09_26_drive_unknown_0000000009.png"


def test_lidar_layout_defaults_and_limits_are_the_documented_ones(tmp_path: Path) -> None:
    """docs/own_rig.md's mine.yaml: 2240 firings a revolution (the HDL-64E's 0.161°) and 2 m by default; at most
    256 beams, strictly descending, a multiple of 32 in 320..8192 firings, 0.1..10 m."""
    from regnet_pl.data.synthetic.lidar import load_lidar

    example = re.search(r"```yaml\n(# mine\.yaml.*?)```", (REPO_ROOT / "docs/own_rig.md").read_text(), re.S)
    (tmp_path / "mine.yaml").write_text(example.group(1))
    mine = load_lidar(tmp_path / "mine.yaml")
    assert (len(mine.elevations_deg), mine.azimuth_steps, mine.min_range_m) == (16, 1792, 2.0)
    (tmp_path / "bare.yaml").write_text("elevations_deg: [2.0, -24.8]\n")
    bare = load_lidar(tmp_path / "bare.yaml")
    assert (bare.azimuth_steps, bare.min_range_m) == (2240, 2.0)
    assert 360 / bare.azimuth_steps == pytest.approx(0.161, abs=5e-4)
    good = {"elevations_deg": [2.0, -24.8]}
    for change, ok in (({"azimuth_steps": 320}, True), ({"azimuth_steps": 8192}, True),
                       ({"azimuth_steps": 288}, False), ({"azimuth_steps": 8224}, False),
                       ({"azimuth_steps": 1000}, False), ({"min_range_m": 0.1}, True), ({"min_range_m": 10}, True),
                       ({"min_range_m": 0.09}, False), ({"min_range_m": 10.5}, False),
                       ({"elevations_deg": [10 - 0.1 * i for i in range(256)]}, True),
                       ({"elevations_deg": [10 - 0.1 * i for i in range(257)]}, False),
                       ({"elevations_deg": [-24.8, 2.0]}, False)):
        (tmp_path / "l.yaml").write_text(yaml.safe_dump({**good, **change}))
        if ok:
            load_lidar(tmp_path / "l.yaml")
        else:
            with pytest.raises(ValueError, match=r"l\.yaml: "):
                load_lidar(tmp_path / "l.yaml")


class _Grabbed(Exception):
    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.parser = parser


def tool_options(name: str) -> set[str]:
    """The option strings ``regnet <name>`` takes, from its own parser."""
    module, function = TOOLS[name][0].split(":")

    def grab(self: argparse.ArgumentParser, args: object = None, namespace: object = None) -> object:
        raise _Grabbed(self)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", grab)
        with pytest.raises(_Grabbed) as grabbed:
            getattr(importlib.import_module(module), function)([])
    return set(grabbed.value.parser._option_string_actions)


def documented_inline_flags() -> list[tuple[str, str, str]]:
    """(doc, tool, flag) of every ``--flag`` in an inline ``regnet <tool> …`` code span; what follows a bare ``--``
    goes to LightningCLI (``regnet experts -- --data.root=…``), not to the tool."""
    found = []
    for doc in DOCS:
        text = re.sub(r"^```.*?^```", "", (REPO_ROOT / doc).read_text(), flags=re.S | re.M)
        for span in re.findall(r"`(regnet [a-z-]+[^`]*)`", text):
            tool, _, rest = span.removeprefix("regnet ").partition(" ")
            if tool in TOOLS:
                own = re.split(r"(?:^|\s)--(?:\s|$)", rest)[0]
                found += [(doc, tool, flag) for flag in re.findall(r"(?<![\w-])--[a-zA-Z][\w-]*", own)]
    return found


def test_the_docs_name_tool_flags_inline() -> None:
    """The extraction the next test runs on finds the flags of the docs' prose."""
    found = {(tool, flag) for _, tool, flag in documented_inline_flags()}
    assert {("check", "--overlays"), ("synth", "--rig"), ("pair", "--force")} <= found


@pytest.mark.parametrize(("doc", "tool", "flag"), sorted(set(documented_inline_flags())))
def test_inline_documented_flags_exist(doc: str, tool: str, flag: str) -> None:
    """A flag the prose gives a command (``regnet pair --force``) is one that command takes, spelt so."""
    assert flag in tool_options(tool), f"{doc}: `regnet {tool} … {flag}`: regnet {tool} has no such option"


def test_the_own_rig_data_config_example_trains_on_own_rig_folders(kitti_sample_root: Path, tmp_path: Path) -> None:
    """docs/own_rig.md's my_rig.yaml (globs relative to data.root, an empty test split, no test perturbations)
    is a data config the experts' fits take, composed as `regnet experts --data-config my_rig.yaml` composes it."""
    import textwrap

    from regnet_pl.data.kitti import KittiRawDrive
    from regnet_pl.data.rig import write_rig_calib
    from regnet_pl.training import run_lightning_cli

    text = (REPO_ROOT / "docs/own_rig.md").read_text()
    example = re.search(r"```yaml\n( *seed_everything: 0\n *data:\n *root: recordings.*?)^ *```", text, re.S | re.M)
    config = yaml.safe_load(textwrap.dedent(example.group(1)))
    drive = KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown")
    folder = drive.folder
    for day in ("my_rig_day1", "my_rig_day2", "my_rig_day3"):
        rig = tmp_path / "recordings" / day
        rig.mkdir(parents=True)
        (rig / "images").symlink_to(folder / "image_02" / "data")
        (rig / "points").symlink_to(folder / "velodyne_points" / "data")
        write_rig_calib(rig / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size)
    config["data"]["root"] = str(tmp_path / "recordings")
    config["data"]["crop"] = [370, 1224]  # the example's 704×1280 is a 720p camera's; the sample is 375×1242
    (tmp_path / "my_rig.yaml").write_text(yaml.safe_dump(config))
    configs = [tmp_path / "my_rig.yaml", REPO_ROOT / "conf" / "cpu_small.yaml",
               REPO_ROOT / "conf" / "experts" / "e1_20deg_1.5m.yaml"]
    cli = run_lightning_cli([*(a for c in configs for a in ("--config", str(c))), "--trainer.logger=false"], run=False)
    cli.datamodule.setup("fit")
    # ten frames a day: days 1 and 2 train, day 3 validates with perturbations drawn once into data.root
    assert [len(cli.datamodule.datasets[split]) for split in ("train", "val")] == [20, 10]
    assert (tmp_path / "recordings" / "val_20deg_1.5m.csv").is_file()


def _calib_text(path: Path) -> dict[str, np.ndarray]:
    """A KITTI calibration file's numeric entries (its calib_time line is text)."""
    entries = {}
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        try:
            entries[key] = np.array(values.split(), float)
        except ValueError:
            continue
    return entries


def test_kittis_camera_2_sits_0_29_m_from_the_lidar_0_27_m_of_it_forward(kitti_sample_root: Path) -> None:
    """docs/own_rig.md's yardstick for the 5 m check: on 2011_09_26, T_cam_velo = [I | K⁻¹ P_rect_02[:, 3]] ·
    R_rect_00 · [R|T] puts camera 2 0.29 m from the LiDAR, 0.27 m ahead of it; computed from the text files."""
    from regnet_pl.data.kitti import KittiRawDrive

    date = kitti_sample_root / "2011_09_26"
    cam, velo = _calib_text(date / "calib_cam_to_cam.txt"), _calib_text(date / "calib_velo_to_cam.txt")
    P = cam["P_rect_02"].reshape(3, 4)
    offset, rect, rigid = np.eye(4), np.eye(4), np.eye(4)
    offset[:3, 3] = np.linalg.solve(P[:, :3], P[:, 3])
    rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    rigid[:3, :3], rigid[:3, 3] = velo["R"].reshape(3, 3), velo["T"]
    T = offset @ rect @ rigid
    np.testing.assert_allclose(KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown").T_cam_velo, T,
                               rtol=0, atol=1e-12)
    camera_in_lidar = -T[:3, :3].T @ T[:3, 3]
    assert round(float(np.linalg.norm(camera_in_lidar)), 2) == 0.29 and round(float(camera_in_lidar[0]), 2) == 0.27


def test_pykittis_camera_2_offset_keeps_only_x_and_differs_by_the_documented_mm(kitti_sample_root: Path) -> None:
    """docs/own_rig.md: pykitti's T_cam2_velo takes t = (P_rect_02[0, 3] / fx, 0, 0); K⁻¹ P_rect_02[:, 3] differs
    from it by 2.3 mm in x, 0.4 mm in y and 2.7 mm in z on 2011_09_26."""
    P = _calib_text(kitti_sample_root / "2011_09_26" / "calib_cam_to_cam.txt")["P_rect_02"].reshape(3, 4)
    t = np.linalg.solve(P[:, :3], P[:, 3])
    pykitti = np.array([P[0, 3] / P[0, 0], 0.0, 0.0])
    np.testing.assert_allclose(np.round(np.abs(t - pykitti) * 1e3, 1), [2.3, 0.4, 2.7], rtol=0, atol=0)
