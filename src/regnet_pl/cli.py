"""The ``regnet`` (and ``lightning``) command.

``fit``/``validate``/``test``/``predict`` go to LightningCLI (jsonargparse configs); every other
subcommand is a small tool that lives next to what it drives and exposes ``main(argv) -> int``.
Bad input ends with one line naming the file or key and exit code 2 (``REGNET_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import errno
import importlib
import os
import re
import signal
import sys
import warnings

from regnet_pl.exits import Interrupts, debugging, interrupted, program
from regnet_pl.tracking import first_line, provenance, provenance_line, use_http_defaults

# subcommand -> (module:function, one-line help). Imported lazily so `regnet synth` never loads Lightning.
TOOLS: dict[str, tuple[str, str]] = {
    "synth": ("regnet_pl.data.synthetic.cli:main", "generate synthetic drives in the KITTI raw layout"),
    "check": ("regnet_pl.data.rig:main", "check an own-rig / KITTI folder and say what is wrong with it"),
    "pair": ("regnet_pl.data.pairing:main", "pair an own rig's time-stamped images and scans (frames.csv)"),
    "bag": ("regnet_pl.data.rosbag:main", "convert a ROS 1 / ROS 2 bag into an own-rig folder (no ROS needed)"),
    "experts": ("regnet_pl.experts:main", "train the five experts and write the cascade files"),
    "evaluate": ("regnet_pl.evaluation:main",
                 "evaluate a cascade or a classical baseline (edge, mi) with the paper's protocol (MLflow)"),
    "demo": ("regnet_pl.demo:main", "the main job on the embedded synthetic data: synth, train, evaluate"),
    "sweep": ("regnet_pl.sweep:main", "run an Optuna study (sweeps/*.yaml), tracked in MLflow"),
    "calibrate": ("regnet_pl.calibrate:main", "estimate T_cam_velo of a drive or own rig with a cascade"),
    "monitor": ("regnet_pl.monitor:main", "stream frames, filter online, flag a decalibration"),
    "pretrain-rgb": ("regnet_pl.pretext:main",
                     "pretrain the RGB stream on the rig's own data (predict LiDAR depth), for model.rgb_weights"),
    "export": ("regnet_pl.export:main", "export experts or a cascade as TorchScript / torch.export / ONNX"),
}
LIGHTNING_SUBCOMMANDS = {
    "fit": "train one expert (--config conf/…; --ckpt_path last resumes)",
    "validate": "val/* metrics of a checkpoint (--ckpt_path FILE | best | last)",
    "test": "test/* metrics of a checkpoint on the test split (--ckpt_path)",
    "predict": "φ̂ and T̂ per test frame into predictions.csv (--ckpt_path)",
}


def _usage() -> str:
    prog = program()
    lines = [f"usage: {prog} <command> [options]    ({prog} --version: versions for a bug report)", "",
             f"training (LightningCLI, see `{prog} fit --help`):"]
    width = max(map(len, TOOLS))
    lines += [f"  {name:<{width}} {help_}" for name, help_ in LIGHTNING_SUBCOMMANDS.items()]
    lines += ["", "tools:"]
    lines += [f"  {name:<{width}} {help_}" for name, (_, help_) in TOOLS.items()]
    return "\n".join(lines)


# where a ValueError says what is wrong with the user's input: regnet's own checks, and the configs' parsers and
# checks of Lightning and jsonargparse. One from elsewhere (multiprocessing's "bad value(s) in fds_to_keep") is a
# fault to report, with its traceback
_INPUT_CHECKERS = tuple(f"{os.sep}{name}{os.sep}" for name in ("regnet_pl", "lightning", "jsonargparse"))


_DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


def _raised_in(err: BaseException) -> str:
    """The file of the code that raised ``err`` (a DataLoader worker's, for the error it re-raises)."""
    text = str(err)
    if "\nOriginal Traceback" in text:
        files = re.findall(r'File "([^"]+)"', text)
        return files[-1] if files else ""
    tb = err.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb.tb_frame.f_code.co_filename if tb is not None else ""


def _is_bad_input(err: Exception) -> bool:
    # an OSError about a path the user gave, or a full (read-only) disk, which a traceback would not mend; a dropped
    # connection keeps its traceback
    if isinstance(err, FileNotFoundError | NotADirectoryError) or (
            isinstance(err, OSError) and (err.filename is not None or err.errno in _DISK_ERRNOS)):
        return True
    if isinstance(err, ValueError):
        return err.__traceback__ is None or any(place in _raised_in(err) for place in _INPUT_CHECKERS)
    # Lightning is imported only by the commands that train; if it is not loaded, it raised nothing
    lightning = sys.modules.get("lightning.fabric.utilities.exceptions")
    return lightning is not None and isinstance(err, lightning.MisconfigurationException)


def _message(err: Exception) -> str:
    """The error's own line; torch's DataLoader re-raises a worker's error with the worker's traceback in
    its message, whose last line is ``module.Type: message``."""
    text = str(err)
    if "\nOriginal Traceback" not in text:
        return text
    last = text.rstrip().splitlines()[-1]
    kind, sep, message = last.partition(": ")
    return message if sep and kind.rsplit(".", 1)[-1] == type(err).__name__ else last


_python_formatwarning = warnings.formatwarning


def _formatwarning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                   line: str | None = None) -> str:
    """Our warnings as one line: their text names the file and the fault, and Python's default format would
    add the warning's place in regnet_pl's source, which tells a user nothing."""
    if issubclass(category, UserWarning) and f"{os.sep}regnet_pl{os.sep}" in filename:
        return f"warning: {message}\n"
    return _python_formatwarning(message, category, filename, lineno, line)


def main(argv: list[str] | None = None) -> int:
    use_http_defaults()
    previous, warnings.formatwarning = warnings.formatwarning, _formatwarning
    replaced = Interrupts.install()
    try:
        return _main(list(sys.argv[1:] if argv is None else argv))
    except BrokenPipeError:
        # `regnet check DIR | head`: the reader left; the shell's code for it, not a traceback (and none at exit,
        # when Python flushes stdout into the closed pipe)
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):  # stdout is no file (captured)
            pass
        return 141
    finally:
        warnings.formatwarning = previous
        # ==, not is: each look-up of a classmethod makes a new bound method, so `is` never held and the handler
        # stayed after main returned
        if replaced is not None and signal.getsignal(signal.SIGINT) == Interrupts.handler:
            signal.signal(signal.SIGINT, replaced)


def _main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(provenance_line(provenance()))  # a bug report names the commit too, and whether it had changes
        return 0
    command = argv[0]
    label = f"{program()} {command}"
    if command not in TOOLS and command not in LIGHTNING_SUBCOMMANDS and not command.startswith("-"):
        print(f"{program()}: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        if command in TOOLS:
            module_name, func_name = TOOLS[command][0].split(":")
            func = getattr(importlib.import_module(module_name), func_name)
            return int(func(argv[1:]) or 0)
        from regnet_pl.training import run_lightning_cli

        run_lightning_cli(argv)
        return 0
    except SystemExit as exit_:
        # Lightning ends a fit stopped by SIGTERM (Slurm's preemption, docker stop, timeout) with a SystemExit of
        # no code, which exited 0: `regnet experts && regnet evaluate` went on with an unfinished expert
        exceptions = sys.modules.get("lightning.pytorch.utilities.exceptions")
        if exceptions is not None and isinstance(exit_, exceptions.SIGTERMException):
            print(f"{label}: stopped by SIGTERM", file=sys.stderr)
            return 143
        if interrupted(exit_):
            print(f"{label}: interrupted", file=sys.stderr)
            return 130
        raise
    except KeyboardInterrupt:
        if debugging():
            raise
        print(f"{label}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        # bad input (DataError is a ValueError), an unwritable output (OSError names the path) or a trainer
        # setting Lightning refuses: one clear line, not a traceback
        tracking = sys.modules.get("mlflow.exceptions")
        if tracking is not None and isinstance(err, tracking.MlflowException) and not debugging():
            # a tracking server that went away mid-run (or refuses the credentials): 272 lines of retries before
            _say(f"{label}: error: MLflow: {first_line(err)} (what was done up to the last checkpoint "
                 "is kept)")
            return 1
        if not _is_bad_input(err) or debugging():
            raise
        _say(f"{label}: error: {_message(err)}", err)
        return 2


def _say(line: str, err: Exception | None = None) -> None:
    """``line`` on stderr once, not once per DDP rank (each process runs this): rank 0 says it. A non-zero rank says
    ``err`` too (prefixed ``[rank: N]``) when it is an error of its own data (a DataError or an OSError naming a
    file: a frame only that rank loads) that came up while the ranks trained together: rank 0 then saw only its
    peer's closed connection, and nothing named the file. A setting refused (by Lightning, or by a check such as
    on_train_start's, met alike by every rank after they joined), or an error before the ranks joined, stays rank
    0's to say."""
    rank = os.environ.get("RANK", os.environ.get("LOCAL_RANK", "0"))
    if rank in ("0", ""):
        print(line, file=sys.stderr)
    elif err is not None and _during_distributed_run(err):
        print(f"[rank: {rank}] {line}", file=sys.stderr, flush=True)


def _during_distributed_run(err: Exception) -> bool:
    """Whether ``err`` came up after this process joined its process group, and is an error of the data this rank
    read (a DataError, an OSError naming a file), not a setting every rank refuses alike."""
    dist = sys.modules.get("torch.distributed")
    if dist is None or not dist.is_available() or not dist.is_initialized():
        return False
    from regnet_pl.data.frame import DataError

    return isinstance(err, DataError) or (isinstance(err, OSError) and err.filename is not None)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
