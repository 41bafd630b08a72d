"""Oracles for the `regnet` dispatcher that mutation testing showed missing: which module each subcommand runs and
with what arguments, the short options, where the unknown-command text goes, what REGNET_DEBUG does to each kind of
ending, the MLflow HTTP defaults main sets, and which errors are one line (and said by which rank)."""

from __future__ import annotations

import errno
import importlib
import os
import sys
from pathlib import Path

import pytest

from regnet_pl import cli
from regnet_pl.cli import _is_bad_input, _message, _raised_in, _say, main

# subcommand -> the module whose main(argv) it runs: what README and `regnet --help` promise
ROUTES = {
    "synth": "regnet_pl.data.synthetic.cli", "check": "regnet_pl.data.rig", "pair": "regnet_pl.data.pairing",
    "bag": "regnet_pl.data.rosbag", "experts": "regnet_pl.experts", "evaluate": "regnet_pl.evaluation",
    "demo": "regnet_pl.demo", "sweep": "regnet_pl.sweep", "calibrate": "regnet_pl.calibrate",
    "monitor": "regnet_pl.monitor", "pretrain-rgb": "regnet_pl.pretext", "export": "regnet_pl.export",
}


@pytest.fixture
def lightning_calls(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    from regnet_pl import training

    calls: list[list[str]] = []
    monkeypatch.setattr(training, "run_lightning_cli", lambda argv: calls.append(list(argv)))
    return calls


@pytest.mark.parametrize("command, module", ROUTES.items())
def test_each_tool_runs_its_modules_main_with_the_arguments_after_the_command(command, module, monkeypatch):
    calls = []
    monkeypatch.setattr(importlib.import_module(module), "main", lambda argv: calls.append(argv) or 3)
    assert main([command, "a", "--b", "c"]) == 3  # the tool's exit code is the command's
    assert calls == [["a", "--b", "c"]]
    monkeypatch.setattr(importlib.import_module(module), "main", lambda argv: None)
    assert main([command]) == 0


@pytest.mark.parametrize("command", ["fit", "validate", "test", "predict"])
def test_lightning_subcommands_get_the_whole_command_line(command, lightning_calls):
    assert main([command, "--config", "c.yaml"]) == 0
    assert lightning_calls == [[command, "--config", "c.yaml"]]


def test_an_option_before_the_subcommand_goes_to_lightningcli(lightning_calls):
    # `regnet --config c.yaml fit`: LightningCLI takes a config before the subcommand, it is no unknown command
    assert main(["--config", "c.yaml", "fit"]) == 0
    assert lightning_calls == [["--config", "c.yaml", "fit"]]


@pytest.mark.parametrize("argv", [[], ["-h"], ["--help"]])
def test_no_command_and_the_short_help_print_the_usage(argv, capsys):
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: regnet <command> [options]")
    # every subcommand is listed, the tools with the help column aligned to the longest name
    width = max(map(len, ROUTES))
    for command in ["fit", "validate", "test", "predict", *ROUTES]:
        assert f"\n  {command:<{width}} " in out


def test_no_argv_reads_the_command_line(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["regnet", "-h"])
    assert main() == 0
    assert capsys.readouterr().out.startswith("usage: regnet")


def test_the_short_version_option_prints_the_version_and_commit(capsys):
    from regnet_pl import __version__

    assert main(["-V"]) == 0
    first, second = capsys.readouterr().out.splitlines()[:2]
    assert first.startswith(f"regnet-pl {__version__} (Python ") and second.startswith("git commit ")


def test_an_unknown_command_is_said_on_stderr_with_the_usage(capsys):
    assert main(["frobnicate"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("regnet: unknown command 'frobnicate'\n\nusage: regnet <command>")


def _raise(err: BaseException):
    def tool(argv):
        raise err

    return tool


def test_regnet_debug_shows_the_traceback_of_ctrl_c_and_of_an_mlflow_error(monkeypatch, capsys):
    from mlflow.exceptions import MlflowException

    from regnet_pl.data import pairing

    monkeypatch.setattr(pairing, "main", _raise(MlflowException("API request failed")))
    assert main(["pair", "x"]) == 1
    assert capsys.readouterr().err.startswith("regnet pair: error: MLflow: API request failed")
    monkeypatch.setenv("REGNET_DEBUG", "1")
    with pytest.raises(MlflowException):
        main(["pair", "x"])
    monkeypatch.setattr(pairing, "main", _raise(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        main(["pair", "x"])


def test_a_lightning_command_names_itself_in_its_one_line_error(monkeypatch, capsys):
    from regnet_pl.data import rig

    monkeypatch.setattr(sys, "argv", ["/venv/bin/lightning", "check"])
    monkeypatch.setattr(rig, "main", _raise(FileNotFoundError(2, "No such file or directory", "drive")))
    assert main(["check", "drive"]) == 2
    assert capsys.readouterr().err == "lightning check: error: [Errno 2] No such file or directory: 'drive'\n"


def test_main_sets_the_mlflow_http_defaults(monkeypatch):
    from regnet_pl.data import rig

    monkeypatch.setattr(rig, "main", lambda argv: 0)
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "")
    monkeypatch.delenv("MLFLOW_HTTP_REQUEST_TIMEOUT")
    main(["check", "x"])
    assert os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] == "20"


@pytest.mark.parametrize("err", [
    NotADirectoryError(20, "Not a directory", "drive/image_02"),
    NotADirectoryError("drive/image_02: not a folder"),  # regnet's own, with no filename attribute
    FileNotFoundError("expert e1: training wrote no checkpoint in ckpt/e1"),
    OSError(errno.EROFS, "Read-only file system"),
    OSError(errno.EDQUOT, "Disk quota exceeded"),
    PermissionError(13, "Permission denied", "results.json"),
    ValueError("raised nowhere: no traceback"),
])
def test_errors_about_paths_disks_and_values_are_bad_input(err):
    assert _is_bad_input(err)


def _raised_by(filename: str, err: Exception) -> Exception:
    """``err`` with a traceback whose last frame is in ``filename``."""
    try:
        exec(compile("raise err", filename, "exec"), {"err": err})
    except Exception as raised:  # noqa: BLE001 - the one given
        return raised
    raise AssertionError("not raised")


def test_a_value_error_is_input_by_the_file_of_its_last_frame():
    for place in ("regnet_pl", "lightning", "jsonargparse"):
        assert _is_bad_input(_raised_by(str(Path("/x", place, "core.py")), ValueError("bad")))
    assert not _is_bad_input(_raised_by(str(Path("/x", "numpy", "core.py")), ValueError("bad")))
    # a checker calling into other code: the frame that raised counts, not the first
    err = _raised_by(str(Path("/x", "numpy", "core.py")), ValueError("bad"))
    assert _raised_in(err).endswith(str(Path("numpy", "core.py")))


def test_a_worker_error_is_placed_by_the_last_file_of_its_original_traceback():
    text = ('Caught ValueError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n'
            '  File "/x/torch/utils/data/_utils/worker.py", line 1, in _worker_loop\n'
            '  File "/x/regnet_pl/data/files.py", line 2, in load\nValueError: bad frame')
    assert _raised_in(ValueError(text)) == "/x/regnet_pl/data/files.py"


def test_a_worker_message_of_another_type_keeps_its_type():
    # torch re-raises some worker errors as another type: the last line then says which error it was
    text = "Caught KeyError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\nKeyError: 'k'"
    assert _message(RuntimeError(text)) == "KeyError: 'k'"


def test_regnet_pl_deprecation_warnings_keep_their_place():
    line = cli._formatwarning(DeprecationWarning("old"), DeprecationWarning,
                              str(Path("src", "regnet_pl", "x.py").resolve()), 7, "")
    assert line != "warning: old\n" and "x.py:7" in line
    theirs = cli._formatwarning(UserWarning("theirs"), UserWarning, "/x/lightning/a.py", 3, "")
    assert "/x/lightning/a.py:3" in theirs


@pytest.mark.parametrize("env, said", [({}, True), ({"RANK": ""}, True), ({"RANK": "0", "LOCAL_RANK": "1"}, True),
                                       ({"RANK": "1", "LOCAL_RANK": "0"}, False), ({"LOCAL_RANK": "1"}, False)])
def test_rank_zero_says_the_line_by_the_global_rank_first(env, said, monkeypatch, capsys):
    # on a second node LOCAL_RANK is 0 for a process whose global RANK is not: only global rank 0 speaks
    for key in ("RANK", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    _say("regnet fit: error: x")
    assert capsys.readouterr().err == ("regnet fit: error: x\n" if said else "")


def test_a_non_zero_rank_keeps_quiet_before_the_ranks_joined(monkeypatch, capsys):
    import torch.distributed

    from regnet_pl.data.frame import DataError

    monkeypatch.setenv("RANK", "1")
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: False)
    _say("regnet fit: error: f.png: unreadable", DataError("f.png: unreadable"))
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: True)
    _say("regnet fit: error: f.png: unreadable", DataError("f.png: unreadable"))
    assert capsys.readouterr().err == "[rank: 1] regnet fit: error: f.png: unreadable\n"
    _say("regnet fit: error: disk full", OSError(errno.ENOSPC, "No space left on device"))  # every rank's alike
    assert capsys.readouterr().err == ""
