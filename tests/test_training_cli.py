"""`regnet fit` / `lightning fit --config …`: configs, checkpoints, resume, MLflow, bad configs."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import mlflow
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import RichProgressBar

from regnet_pl.cli import main
from regnet_pl.models.regnet import RegNet
from regnet_pl.training import run_lightning_cli

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def smoke_args(data_root: Path, tmp: Path, *extra: str) -> list[str]:
    return ["--config", str(REPO / "conf" / "smoke.yaml"), "--data.root", str(data_root),
            "--checkpoint.dirpath", str(tmp / "ckpt"),
            "--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp / 'mlflow.db'}",
            "--trainer.logger.init_args.save_dir", str(tmp / "mlruns"), *extra]


def test_lightning_fit_config_in_subprocess(tiny_synthetic_root, tmp_path):
    cmd = [str(BIN / "lightning"), "fit", *smoke_args(tiny_synthetic_root, tmp_path)]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    # regression: Lightning's litlogger advert and its own pytree FutureWarning were printed at every fit
    assert "litlogger" not in out.stdout + out.stderr and "LeafSpec" not in out.stderr
    assert "GPU available" in out.stdout + out.stderr  # Lightning's other start-up lines stay
    assert (tmp_path / "ckpt" / "best.ckpt").is_file() and (tmp_path / "ckpt" / "last.ckpt").is_file()
    assert (tmp_path / "config.yaml").is_file()  # beside the checkpoints folder
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    (run,) = client.search_runs([client.get_experiment_by_name("regnet").experiment_id])
    assert {"train/loss", "val/loss", "val/rotation_mae_deg", "val/translation_mae_m"} <= set(run.data.metrics)
    assert run.data.params["representation"] == "dual_quaternion"
    assert run.data.params["seed_everything"] == "0"  # regression: only data.seed was a param
    assert "config.yaml" in [a.path for a in client.list_artifacts(run.info.run_id)]


def _record_start_steps(monkeypatch) -> list[int]:
    """The global step every fit starts at: a resume that ignored --ckpt_path would start at 0, and a fresh
    start can reach the same final step (and, seeded, the same weights)."""
    starts: list[int] = []
    original = RegNet.on_train_start

    def on_train_start(self: RegNet) -> None:
        starts.append(self.global_step)
        original(self)

    monkeypatch.setattr(RegNet, "on_train_start", on_train_start)
    return starts


def test_regnet_fit_checkpoint_carries_inference_state_and_resumes(tiny_synthetic_root, tmp_path, monkeypatch,
                                                                   capsys):
    monkeypatch.chdir(tmp_path)
    starts = _record_start_steps(monkeypatch)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path)]) == 0
    last = tmp_path / "ckpt" / "last.ckpt"
    model = RegNet.load_expert(last)
    assert model.hparams.representation == "dual_quaternion"
    assert (model.hparams.max_rotation_deg, model.hparams.max_translation_m, model.hparams.f) == (20.0, 1.5, 100.0)
    assert tuple(model.hparams.input_size) == (74, 245)  # crop 370×1224 at scale 0.2
    assert model.rgb_mean.abs().sum() > 0 and model.depth_mean.item() > 0  # training statistics stored
    ckpt = torch.load(last, map_location="cpu", weights_only=False)
    assert ckpt["datamodule_hyper_parameters"]["scale"] == 0.2
    assert ckpt["global_step"] == 4
    # resume: continues from step 4 instead of starting over
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", str(last),
                                        "--trainer.max_steps", "6")]) == 0
    # regression: Lightning warned that the folder resumed in was not empty and, resumed at an epoch's end, that
    # val/loss was not logged ("did you call log?")
    assert not [w for w in caught if "not empty" in str(w.message) or "could not find the monitored" in str(w.message)]
    assert torch.load(last, map_location="cpu", weights_only=False)["global_step"] == 6
    assert starts == [0, 4]
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", "last",
                                    "--trainer.max_steps", "7", "--trainer.max_epochs", "50")]) == 0
    # regression: every `--ckpt_path` resume opened a new MLflow run, so one training was split over three
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("regnet").experiment_id
    (run,) = client.search_runs([experiment])
    assert run.info.status == "FINISHED"
    # regression: from an epoch-end checkpoint Lightning 2.6 logged the resumed steps one later (0-3, 5, 6, 8)
    assert [m.step for m in client.get_metric_history(run.info.run_id, "train/loss")] == list(range(7))
    # a resume with other hyperparameters cannot log in that run (MLflow keeps a run's parameters): a new one
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", "last", "--trainer.max_steps", "8",
                                    "--model.lr", "1e-3", "--seed_everything", "1")]) == 0
    new = next(r for r in client.search_runs([experiment]) if r.info.run_id != run.info.run_id)
    assert new.data.tags["regnet.resumed_from"] == run.info.run_id and new.data.params["lr"] == "0.001"
    assert new.data.params["seed_everything"] == "1"
    # regression: the restored optimizer trained on at the checkpoint's lr, 1e-4, while MLflow said 1e-3
    assert torch.load(last, map_location="cpu", weights_only=False)["optimizer_states"][0]["param_groups"][0]["lr"] \
        == pytest.approx(1e-3)
    # regression: MLflow drew every run's name from the seeded `random`, so all fits of one seed shared one name
    names = {r.info.run_name for r in client.search_runs([experiment])}
    assert len(names) == 2 and all(n.startswith("dual_quaternion 20deg 1.5m 20") for n in names)
    # regression: an older checkpoint than the run's last logged its steps into the run a second time
    early = tmp_path / "step6.ckpt"
    shutil.copy(last, early)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", "last", "--trainer.max_steps", "9",
                                    "--model.lr", "1e-3", "--seed_everything", "1")]) == 0
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", str(early), "--trainer.max_steps",
                                    "9", "--model.lr", "1e-3", "--seed_everything", "1",
                                    "--checkpoint.dirpath", str(tmp_path / "again"))]) == 0
    assert "resumes in a new MLflow run, tagged regnet.resumed_from " in capsys.readouterr().out
    again = [r for r in client.search_runs([experiment]) if r.data.tags.get("regnet.resumed_from") == new.info.run_id]
    assert len(again) == 1
    # a checkpoint whose run this store does not hold (another tracking URI) resumes in a new run
    other = f"sqlite:///{tmp_path / 'other.db'}"
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", "last", "--trainer.max_steps", "10",
                                    "--trainer.logger.init_args.tracking_uri", other)]) == 0
    other_client = mlflow.MlflowClient(other)
    (elsewhere,) = other_client.search_runs([other_client.get_experiment_by_name("regnet").experiment_id])
    assert elsewhere.data.tags["regnet.resumed_from"] == new.info.run_id
    # and one of another experiment in a run of that experiment
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", "last", "--trainer.max_steps", "11",
                                    "--trainer.logger.init_args.tracking_uri", other,
                                    "--trainer.logger.init_args.experiment_name", "other")]) == 0
    (moved,) = other_client.search_runs([other_client.get_experiment_by_name("other").experiment_id])
    assert moved.data.tags["regnet.resumed_from"] == elsewhere.info.run_id
    # another seed_everything alone is other hyperparameters too (LogConfigToMLflow logs it)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", "last", "--trainer.max_steps", "12",
                                    "--trainer.logger.init_args.tracking_uri", other,
                                    "--trainer.logger.init_args.experiment_name", "other",
                                    "--seed_everything", "7")]) == 0
    reseeded = next(r for r in other_client.search_runs([other_client.get_experiment_by_name("other").experiment_id])
                    if r.info.run_id != moved.info.run_id)
    assert reseeded.data.tags["regnet.resumed_from"] == moved.info.run_id
    assert reseeded.data.params["seed_everything"] == "7"


@pytest.mark.parametrize("override,message", [
    (["--model.representation", "axis_angle"], "unknown representation 'axis_angle'"),
    (["--model.max_translation_m", "-1"], "max_translation_m must be"),
    (["--model.f", "0"], "f must be"),
    (["--data.scale", "0.01"], "input_size"),
    (["--model.init", "orthogonal"], "init must be one of kaiming, xavier"),
    (["--model.norm", "group"], "norm must be one of none, batch, got 'group'"),
    # regressions: a traceback after the first epoch, a traceback before it, a KeyError traceback in setup,
    # numpy's "negative dimensions" error
    (["--checkpoint.monitor", "val/los"], "checkpoint.monitor: RegNet logs no metric 'val/los'; one of train/loss"),
    (["--checkpoint.mode", "minimize"], "`mode` can be min, max but got minimize"),
    (["--data.val_perturbations", "p_{max_rotation}.csv"],
     "data.val_perturbations: 'p_{max_rotation}.csv' has a placeholder other than {root}, {max_rotation_deg}"),
    (["--data.normalization_samples", "-3"], "data.normalization_samples must be >= 1, got -3"),
    (["--data.photometric", "3"], "data.photometric must be in [0, 2], got 3.0"),
    # regression: MLflow's client retried an absent server silently for minutes
    (["--trainer.logger.init_args.tracking_uri", "http://127.0.0.1:9/"],
     "trainer.logger.init_args.tracking_uri http://127.0.0.1:9/: no MLflow tracking server answers there"),
    # regression: MLflow refused its file store inside jsonargparse, a dozen lines about Union subtypes
    (["--trainer.logger.init_args.tracking_uri", "runs/mlflow.db"],
     "trainer.logger.init_args.tracking_uri runs/mlflow.db: a path, not a tracking URI"),
    # regression: found when the data were set up, after Lightning had opened an MLflow run (left empty, FAILED)
    (["--data.val", "[2011_09_26/nope]"], "2011_09_26/nope: missing folder"),
])
def test_bad_config_fails_before_training_naming_the_key(tiny_synthetic_root, tmp_path, monkeypatch, capsys,
                                                         override, message):
    monkeypatch.chdir(tmp_path)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *override)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "ckpt").exists()
    if (tmp_path / "mlflow.db").exists():  # no run left behind for a fit that never started
        client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
        assert not client.search_runs([e.experiment_id for e in client.search_experiments()])


@pytest.mark.parametrize("option, message", [
    # regression: Lightning's ckpt hyperparameters replaced the configs', training a 20° expert as the e3 config's
    (["--model.max_rotation_deg", "5", "--model.max_translation_m", "0.5"],
     "it was trained with model.max_rotation_deg=20.0, model.max_translation_m=1.5, this fit sets 5.0, 0.5; a resume "
     "keeps the model's settings (lr, rgb_lr_scale, betas, eps, norm_eval_fraction may change, rgb_lr_scale not to "
     "or from 1.0: one optimizer group or two)"),
    # regressions: a traceback from the state dict's size mismatch; a same-size encoding went on silently
    (["--model.representation", "euler"], "model.representation='dual_quaternion', this fit sets 'euler'"),
    (["--model.representation", "quaternion"], "model.representation='dual_quaternion', this fit sets 'quaternion'"),
    (["--model.rgb_lr_scale", "0.1"], "model.rgb_lr_scale=1.0, this fit sets 0.1"),  # one optimizer group, not two
    (["--ckpt_path", "{tmp}/notes.txt"], "notes.txt: not a checkpoint of a RegNet fit"),  # regression: a traceback
    (["--ckpt_path", "{tmp}/nope.ckpt"], "nope.ckpt: no such checkpoint file"),  # regression: an empty FAILED run
    # regression: it trained from scratch after a warning
    (["--ckpt_path", "last", "--checkpoint.dirpath", "{tmp}/other"],
     "--ckpt_path last: no last.ckpt in {tmp}/other (checkpoint.dirpath) to resume from"),
])
def test_a_resume_its_checkpoint_contradicts_is_one_line_before_any_run(smoke_expert_ckpt, tiny_synthetic_root,
                                                                         tmp_path, monkeypatch, capsys, option,
                                                                         message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ckpt").mkdir()
    shutil.copy(smoke_expert_ckpt, tmp_path / "ckpt" / "last.ckpt")
    (tmp_path / "notes.txt").write_text("not a checkpoint\n")
    option = [o.format(tmp=tmp_path) for o in option]
    ckpt = [] if "--ckpt_path" in option else ["--ckpt_path", "last"]
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *ckpt, *option)]) == 2
    err = capsys.readouterr().err
    assert message.format(tmp=tmp_path) in err and "Traceback" not in err
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert not client.search_runs([e.experiment_id for e in client.search_experiments()])


@pytest.mark.parametrize("where, option, message", [
    ("argv", ["--model.lrr", "1e-3"], "unrecognized arguments: --model.lrr 1e-3 (did you mean --model.lr?)"),
    ("argv", ["--trainer.max_stpes", "3"], "(did you mean --trainer.max_steps?)"),
    # regression: argparse took a prefix for the option it starts (a config file's key of that spelling is refused)
    ("argv", ["--trainer.max_step", "3"], "unrecognized arguments: --trainer.max_step 3 (did you mean "
                                          "--trainer.max_steps?)"),
    ("argv", ["--zzz", "1"], "unrecognized arguments: --zzz 1\n"),
    ("yaml", "model:\n  lrr: 0.1\n", "Subcommand 'fit' does not accept option 'model.lrr' (did you mean model.lr?)"),
    ("argv", ["--model.f", "abc"], 'Parser key "model.f":\n  Expected a <class \'float\'>. Got value: abc\n'),
])
def test_a_misspelt_option_is_one_line_with_the_closest_not_a_usage_block_regression(
        tiny_synthetic_root, tmp_path, monkeypatch, capsys, where, option, message):
    """jsonargparse printed LightningCLI's 111-line usage before its error."""
    monkeypatch.chdir(tmp_path)
    if where == "yaml":
        (tmp_path / "typo.yaml").write_text(option)
        option = ["--config", str(tmp_path / "typo.yaml")]
    with pytest.raises(SystemExit) as exit_:
        main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *option)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"regnet fit: error: {message}" in err or message in err.split("regnet fit: error: ", 1)[1]
    assert err.endswith("(regnet fit --help lists the options)\n") and "usage:" not in err
    assert not (tmp_path / "ckpt").exists()


@pytest.mark.parametrize("option, named", [(["--optimizer=torch.optim.SGD", "--optimizer.lr=0.5"], "--optimizer"),
                                           (["--lr_scheduler=torch.optim.lr_scheduler.StepLR",
                                             "--lr_scheduler.step_size=1"], "--lr_scheduler")])
def test_lightnings_optimizer_options_are_refused_and_a_saved_config_with_them_null_loads_regression(
        tiny_synthetic_root, tmp_path, monkeypatch, capsys, option, named):
    """They were taken and then overridden (an SGD trained at model.lr) or ignored (a scheduler alone)."""
    monkeypatch.chdir(tmp_path)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *option)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"regnet fit: error: {named}: RegNet trains with its own Adam") and "Traceback" not in err
    assert not (tmp_path / "ckpt").exists()
    # every config.yaml saved by a fit holds them as null: it must still load
    (tmp_path / "saved.yaml").write_text("optimizer: null\nlr_scheduler: null\n")
    saved = ["--config", str(tmp_path / "saved.yaml")]
    cli = run_lightning_cli(smoke_args(tiny_synthetic_root, tmp_path, *saved), run=False)
    assert cli.config["optimizer"] is None


def test_regression_a_fit_config_with_a_key_twice_trained_with_the_last(tiny_synthetic_root, tmp_path, monkeypatch,
                                                                        capsys):
    """jsonargparse keeps the last of two `model:` sections: a pasted block replaced the lr above it."""
    monkeypatch.chdir(tmp_path)
    extra = tmp_path / "extra.yaml"
    extra.write_text("model:\n  lr: 1.0e-4\ntrainer:\n  max_steps: 2\nmodel:\n  lr: 1.0\n")
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, f"--config={extra}")]) == 2
    err = capsys.readouterr().err
    assert f"{extra}: key 'model' appears more than once in one mapping (lines 1 and 5)" in err
    assert "Traceback" not in err and not (tmp_path / "ckpt").exists()


def test_camera_ratio_is_a_monitor_only_with_swapped_images(tiny_synthetic_root, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monitor = ["--checkpoint.monitor", "val/camera_ratio_translation", "--checkpoint.mode", "max"]
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *monitor)]) == 2
    assert "RegNet logs no metric 'val/camera_ratio_translation'" in capsys.readouterr().err
    cli = run_lightning_cli(smoke_args(tiny_synthetic_root, tmp_path, *monitor, "--data.val_swap_images", "true"),
                            run=False)
    cli.before_fit()  # accepted


def test_validating_on_a_training_drive_warns(tiny_synthetic_root, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    train = "2011_09_26/2011_09_26_drive_0001_sync"
    cli = run_lightning_cli(smoke_args(tiny_synthetic_root, tmp_path, f"--data.val=[{train}]"), run=False)
    with pytest.warns(UserWarning, match=r"data.val shares 1 drive\(s\) with data.train .*memorisation"):
        cli.datamodule.setup("fit")


def test_regression_disabling_the_progress_bar_drops_the_rich_bar(tiny_synthetic_root, tmp_path, monkeypatch):
    # Lightning refused `--trainer.enable_progress_bar false` because the CLI always adds a RichProgressBar
    monkeypatch.chdir(tmp_path)
    cli = run_lightning_cli([*smoke_args(tiny_synthetic_root, tmp_path, "--trainer.enable_progress_bar",
                                                "false")], run=False)
    assert not any(isinstance(c, RichProgressBar) for c in cli.trainer.callbacks)
    assert cli.trainer.progress_bar_callback is None


def test_regression_last_ckpt_is_the_final_step_when_the_monitored_value_did_not_improve(
        tiny_synthetic_root, tmp_path, monkeypatch):
    # Lightning 2.6 wrote last.ckpt only together with a new best one; monitoring `step` in mode min
    # makes every later validation "not improved"
    monkeypatch.chdir(tmp_path)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--checkpoint.monitor=step",
                                    "--checkpoint.mode=min", "--trainer.logger=false")]) == 0
    load = lambda name: torch.load(tmp_path / "ckpt" / name, map_location="cpu", weights_only=False)  # noqa: E731
    assert load("best.ckpt")["global_step"] == 2 and load("last.ckpt")["global_step"] == 4


def test_only_errors_about_the_users_input_become_one_line():
    from regnet_pl.cli import _is_bad_input

    assert _is_bad_input(ValueError("data.crop must be ..."))
    assert _is_bad_input(IsADirectoryError(21, "Is a directory", "results"))  # names the path
    # regression: a full disk was a traceback in calibrate, monitor and check --overlays (plots name no file)
    assert _is_bad_input(OSError(28, "No space left on device"))
    assert not _is_bad_input(ConnectionResetError(104, "Connection reset by peer"))  # keeps its traceback
    assert not _is_bad_input(KeyError("a bug"))


def test_a_value_error_from_outside_the_input_checks_keeps_its_traceback_regression():
    """ddp_spawn's "bad value(s) in fds_to_keep" (multiprocessing's) was printed as `regnet fit: error: …`, a line
    that says nothing; only regnet's, Lightning's and jsonargparse's checks speak of the user's input."""
    import multiprocessing.util

    from regnet_pl.cli import _is_bad_input

    try:
        multiprocessing.util.spawnv_passfds("/bin/true", ["true"], [-5])
    except ValueError as err:
        assert "fds_to_keep" in str(err) and not _is_bad_input(err)
    try:
        RegNet(width=-1.0)
    except ValueError as err:
        assert _is_bad_input(err)


def test_a_bad_frame_in_a_dataloader_worker_is_one_line_not_the_workers_traceback_regression():
    # with data.num_workers >= 1 torch re-raised the DataError with the worker's traceback in its message
    from torch._utils import ExceptionWrapper

    from regnet_pl.cli import _message
    from regnet_pl.data.frame import DataError

    try:
        raise DataError("drive/velodyne_points/data/0000000001.bin: size 1066 bytes is not a multiple of 16")
    except DataError:
        wrapped = ExceptionWrapper(where="in DataLoader worker process 0")
    with pytest.raises(DataError) as err:
        wrapped.reraise()
    assert "Original Traceback" in str(err.value)
    assert _message(err.value) == "drive/velodyne_points/data/0000000001.bin: size 1066 bytes is not a multiple of 16"
    assert _message(ValueError("data.crop: two lines\nof text")) == "data.crop: two lines\nof text"


def test_our_warnings_print_as_one_line_others_keep_their_place():
    from regnet_pl.cli import _formatwarning

    ours = _formatwarning(UserWarning("scan.bin: dropped 5 of 9 points with NaN/inf values"), UserWarning,
                          str(Path("src", "regnet_pl", "data", "files.py").resolve()), 89, "warnings.warn(...)")
    assert ours == "warning: scan.bin: dropped 5 of 9 points with NaN/inf values\n"
    theirs = _formatwarning(DeprecationWarning("old"), DeprecationWarning, "/x/lightning/a.py", 3, "")
    assert "/x/lightning/a.py:3" in theirs


def test_python_dash_m_and_help():
    out = subprocess.run([sys.executable, "-m", "regnet_pl", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for command in ("fit", "validate", "test", "predict", "synth", "check", "evaluate", "sweep"):
        assert command in out.stdout


def test_version_names_regnet_pl_and_the_libraries_results_depend_on(capsys):
    # `regnet --version` was "unrecognized arguments" after LightningCLI's usage
    from regnet_pl import __version__

    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"regnet-pl {__version__} (Python ")
    assert f"torch {torch.__version__}," in out and "opencv-python-headless " in out
    # regression: no commit, which a bug report from a checkout needs
    from regnet_pl.tracking import provenance

    assert out.splitlines()[1].startswith(f"git commit {provenance()['git_commit']}")


def test_a_fit_stopped_by_sigterm_exits_143_and_ctrl_c_in_a_tool_130_regression(monkeypatch, capsys):
    """Lightning's SIGTERMException is a SystemExit of no code: `regnet fit` and `regnet experts` exited 0."""
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    from regnet_pl import training
    from regnet_pl.data import pairing

    def stopped(argv):
        raise SIGTERMException

    monkeypatch.setattr(training, "run_lightning_cli", stopped)
    assert main(["fit", "--config", "x.yaml"]) == 143
    assert "regnet fit: stopped by SIGTERM" in capsys.readouterr().err

    def interrupted(argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(pairing, "main", interrupted)
    assert main(["pair", "somewhere"]) == 130  # a one-line word, not a traceback
    assert capsys.readouterr().err == "regnet pair: interrupted\n"


def test_a_fit_stopped_by_ctrl_c_exits_130_regression(tiny_synthetic_root, tmp_path, monkeypatch, capsys,
                                                     terminal_sigint):
    """Lightning ends a fit it interrupts with SystemExit(1): `regnet fit`, `experts`, `demo` and `pretrain-rgb`
    stopped by Ctrl-C exited 1, while README promises 130 (found by a docs walkthrough)."""
    import signal

    def ctrl_c(self, outputs, batch, batch_idx):
        os.kill(os.getpid(), signal.SIGINT)  # what a terminal sends, through the signal handler

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(RegNet, "on_train_batch_end", ctrl_c)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.logger=false")]) == 130
    assert capsys.readouterr().err.endswith("regnet fit: interrupted\n")
    # a SystemExit(1) of its own (no Ctrl-C) stays 1
    monkeypatch.setattr("regnet_pl.training.run_lightning_cli", lambda argv: sys.exit(1))
    with pytest.raises(SystemExit) as exit_:
        main(["fit"])
    assert exit_.value.code == 1


def test_main_puts_back_the_sigint_handler_and_the_warning_format_it_replaced_regression(monkeypatch,
                                                                                        terminal_sigint):
    """main compared the SIGINT handler with `is Interrupts.handler`, a new bound method at each look-up: the
    comparison never held, and regnet's handler stayed installed after main returned (a program or a test calling
    main kept it)."""
    import signal
    import warnings

    from regnet_pl.data import rig

    monkeypatch.setattr(rig, "main", lambda argv: 0)
    # one no earlier main can have left in place
    monkeypatch.setattr(warnings, "formatwarning", lambda *args, **kwargs: "theirs\n")
    before = warnings.formatwarning
    assert main(["check", "somewhere"]) == 0
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # terminal_sigint's, which regnet replaces
    assert warnings.formatwarning is before


def test_output_into_a_closed_pipe_ends_quietly_regression(monkeypatch, capsys):
    """`regnet check DIR | head -5` ended in a BrokenPipeError traceback."""
    from regnet_pl.data import rig

    def broken(argv):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(rig, "main", broken)
    assert main(["check", "somewhere"]) == 141  # 128 + SIGPIPE, what the shell reports for it
    assert "Traceback" not in capsys.readouterr().err


def test_unknown_command():
    assert main(["frobnicate"]) == 2


@pytest.mark.slow
def test_ddp_spawn_on_cpu_trains_regression(tiny_synthetic_root, tmp_path, capfd):
    """The data set up early (to refuse a bad drive before the MLflow run) were pickled into the spawned processes,
    and `--trainer.strategy=ddp_spawn` always failed with "bad value(s) in fds_to_keep". The processes also
    printed torch's LeafSpec FutureWarning, which the parent filters."""
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.strategy=ddp_spawn",
                                    "--trainer.accelerator=cpu", "--trainer.devices=2")]) == 0
    assert (tmp_path / "ckpt" / "last.ckpt").is_file()
    assert "LeafSpec" not in capfd.readouterr().err


@pytest.mark.slow
def test_ddp_two_cpu_processes(tiny_synthetic_root, tmp_path):
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    cmd = [str(BIN / "regnet"), "fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.strategy", "ddp",
                                                   "--trainer.accelerator", "cpu", "--trainer.devices", "2")]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "ckpt" / "last.ckpt").is_file()


def test_the_same_seed_trains_the_same_weights_with_a_data_worker_and_batchnorm(tiny_synthetic_root, tmp_path):
    """Training is reproducible, as the accuracy bench needs (its e1 after 15k steps matched an earlier run's to
    the bit): the decalibrations and photometric jitters drawn in a DataLoader worker, the initialisation and
    BatchNorm's running statistics all follow seed_everything, and another seed changes them."""
    def weights(name: str, seed: int) -> dict[str, torch.Tensor]:
        run_lightning_cli(["fit", "--config", str(REPO / "conf" / "smoke.yaml"), f"--data.root={tiny_synthetic_root}",
                           f"--checkpoint.dirpath={tmp_path / name}", "--trainer.logger=false",
                           "--model.norm=batch", "--model.norm_eval_fraction=0.5", "--data.num_workers=1",
                           "--data.photometric=1.0", f"--seed_everything={seed}"])
        return torch.load(tmp_path / name / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]

    first, again, other = weights("a", 0), weights("b", 0), weights("c", 1)
    assert first.keys() == again.keys()
    assert [k for k in first if not torch.equal(first[k], again[k])] == []
    assert any(k.endswith("running_mean") for k in first)
    assert [k for k in first if not torch.equal(first[k], other[k])] != []


# validation every 3 steps; at every epoch's end (bounded by max_epochs too); none, so checkpoints at epochs' ends
SCHEDULES = {"steps": ["--trainer.val_check_interval=3", "--trainer.check_val_every_n_epoch=null"],
             "epoch_end": ["--trainer.max_epochs=3"],
             "no_validation": ["--trainer.limit_val_batches=0", "--checkpoint.monitor=null"]}


@pytest.mark.parametrize("ranks, schedule, stop", [(1, "steps", 3), (1, "epoch_end", 4), (1, "no_validation", 4),
                                                   pytest.param(2, "steps", 3, marks=pytest.mark.slow),
                                                   pytest.param(2, "epoch_end", 4, marks=pytest.mark.slow)])
def test_a_fit_resumed_from_last_ckpt_trains_the_weights_of_the_uninterrupted_one_regression(tmp_path, ranks,
                                                                                             schedule, stop,
                                                                                             monkeypatch):
    """`--ckpt_path last` mid-epoch (last.ckpt is written at every validation) replayed the epoch's first batches,
    with a data worker those of epoch 0, so the resumed expert's weights differed from the uninterrupted one's
    (by 5e-4 after 7 smoke steps). From a checkpoint of an epoch's end Lightning 2.6 counted that epoch twice:
    the rest trained on the next epoch's draws, and bounded by max_epochs too it stopped an epoch early.
    8 frames (per rank), batches of 2: 4 steps an epoch, 10 steps in all."""
    from regnet_pl.data.synthetic import generate

    generate(tmp_path / "data", drives=2, frames=8 * ranks, seed=0, progress=False)
    starts = _record_start_steps(monkeypatch)  # in-process fits only (ranks 1)
    ddp = ["--trainer.strategy=ddp", "--trainer.accelerator=cpu", f"--trainer.devices={ranks}"] if ranks > 1 else []

    def fit(name: str, steps: int, *extra: str) -> None:
        args = ["fit", "--config", str(REPO / "conf" / "smoke.yaml"), f"--data.root={tmp_path / 'data'}",
                f"--checkpoint.dirpath={tmp_path / name}", "--trainer.logger=false", f"--trainer.max_steps={steps}",
                "--data.num_workers=1", "--trainer.enable_progress_bar=false", *SCHEDULES[schedule], *ddp, *extra]
        if ranks == 1:
            run_lightning_cli(args)
            return
        out = subprocess.run([str(BIN / "regnet"), *args], cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]

    fit("uninterrupted", 10)
    fit("resumed", stop)
    fit("resumed", 10, f"--ckpt_path={tmp_path / 'resumed' / 'last.ckpt'}")
    a, b = (torch.load(tmp_path / name / "last.ckpt", map_location="cpu", weights_only=False)
            for name in ("uninterrupted", "resumed"))
    assert a["global_step"] == b["global_step"] == 10
    assert starts == ([0, 0, stop] if ranks == 1 else [])
    assert a["epoch"] == b["epoch"]
    # the step the loggers log at: one too many after an epoch-end validation's checkpoint, without the rewrite
    assert b["loops"]["fit_loop"]["epoch_loop.state_dict"]["_batches_that_stepped"] \
        == a["loops"]["fit_loop"]["epoch_loop.state_dict"]["_batches_that_stepped"]
    assert [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])] == []


def test_the_progress_bar_of_a_run_bounded_by_steps_counts_steps_not_epoch_minus_two_regression():
    """Lightning's rich bar showed "Epoch 199/-2" under max_epochs: -1 (every demo and expert run)."""
    from types import SimpleNamespace

    from regnet_pl.training import ProgressBar

    bar = ProgressBar()
    bar._trainer = SimpleNamespace(max_epochs=-1, max_steps=2000, global_step=1800)
    assert bar._get_train_description(199).strip() == "Epoch 199 (step 1800 of 2000)"
    bar._trainer = SimpleNamespace(max_epochs=10, max_steps=-1, global_step=0)
    assert bar._get_train_description(3).strip() == "Epoch 3/9"


@pytest.mark.parametrize("argv", [
    ["evaluate", "--method", "edge", "--data", "nowhere", "--perturbations", "none.csv", "--no-mlflow"],
    ["synth", "--out", "x", "--frames", "0"],
    ["sweep", "--config", "no_such_sweep.yaml"],
])
def test_regnet_debug_shows_the_traceback_of_every_command_regression(argv, tmp_path, monkeypatch, capsys):
    """`regnet evaluate` (and synth, experts, demo, sweep) said their errors in one line also under REGNET_DEBUG=1,
    which cli's docstring promises shows the traceback."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert capsys.readouterr().err.count("\n") == 1  # one line
    monkeypatch.setenv("REGNET_DEBUG", "1")
    with pytest.raises((ValueError, OSError)):
        main(argv)


def test_a_new_fit_moves_an_earlier_trainings_checkpoints_aside_and_last_resumes_the_file_checked_regression(
        tiny_synthetic_root, tmp_path, monkeypatch, capsys):
    """A second fit into the same checkpoint.dirpath wrote best-v1.ckpt / last-v1.ckpt beside the first's;
    `--ckpt_path last` was checked against last.ckpt (the 20° expert) while Lightning restored the newest
    last*.ckpt (the 5° one), which then trained on as a 20° expert."""
    monkeypatch.chdir(tmp_path)
    e3 = [str(REPO / "conf" / "experts" / "e3_5deg_0.5m.yaml"), "--checkpoint.dirpath", str(tmp_path / "ckpt")]
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps=2")]) == 0
    first = (tmp_path / "ckpt" / "best.ckpt").read_bytes()
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--config", *e3, "--trainer.max_steps=2")]) == 0
    assert "the checkpoints of an earlier training in" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["best.ckpt", "last.ckpt"]
    (kept,) = tmp_path.glob("ckpt-before-*")
    assert (kept / "best.ckpt").read_bytes() == first and (kept / "config.yaml").is_file()
    # the e3 checkpoint is what `last` names now, and a 20° resume of it is refused
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps=4",
                                    "--ckpt_path", "last")]) == 2
    assert "model.max_rotation_deg=5.0" in capsys.readouterr().err
    restored = []
    monkeypatch.setattr("lightning.pytorch.Trainer.fit",
                        lambda self, *a, ckpt_path=None, **k: restored.append(ckpt_path))
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--config", *e3, "--trainer.max_steps=3",
                                    "--ckpt_path", "last")]) == 0
    assert restored == [str(tmp_path / "ckpt" / "last.ckpt")]  # the file checked, not Lightning's pick


def test_validate_test_and_predict_need_a_fitting_checkpoint_and_leave_the_fit_alone_regression(
        smoke_expert_ckpt, tiny_synthetic_root, tmp_path, monkeypatch, capsys):
    """validate/test/predict without --ckpt_path scored an untrained network (exit 0); a foreign file was a
    traceback; another data.scale crashed in load_state_dict or silently ran at another input size; each wrote its
    config over the fit's config.yaml (which then no longer started a fit); predict wrote nothing; and every run
    had the same MLflow name."""
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "expert"
    ckpt = run / "checkpoints" / "best.ckpt"
    ckpt.parent.mkdir(parents=True)
    shutil.copy(smoke_expert_ckpt, ckpt)
    config = run / "config.yaml"
    config.write_text("the fit's\n")

    def regnet(command: str, *extra: str) -> int:
        return main([command, *smoke_args(tiny_synthetic_root, tmp_path, "--checkpoint.dirpath", str(ckpt.parent),
                                          *extra)])

    for command, extra, message in [
            ("test", (), "--ckpt_path is required: a fit's checkpoint"),
            ("validate", ("--ckpt_path", str(REPO / "conf" / "smoke.yaml")), "not a checkpoint of a RegNet fit"),
            ("predict", ("--ckpt_path", "last", "--checkpoint.dirpath", str(tmp_path / "none")), "no last.ckpt in"),
            ("validate", ("--ckpt_path", str(ckpt), "--data.scale=0.3"), "set data.crop and data.scale as the fit")]:
        assert regnet(command, *extra) == 2, command
        err = capsys.readouterr().err  # (MLflow's lines creating its database)
        assert message in err.splitlines()[-1] and "Traceback" not in err, err
    for command in ("validate", "test", "predict"):
        assert regnet(command, "--ckpt_path", "best") == 0, command
    assert config.read_text() == "the fit's\n"
    rows = (run / "predictions.csv").read_text().splitlines()
    assert rows[0].startswith("frame_id,phi_roll_deg,") and rows[0].endswith(",T_hat_23")
    assert len(rows) == 1 + 3 and rows[1].startswith("2011_09_26_drive_0002/0000000000,")
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    found = client.search_runs([client.get_experiment_by_name("regnet").experiment_id])
    names = sorted(r.info.run_name.split(" dual_quaternion")[0] for r in found)
    assert names == ["predict expert/best.ckpt", "test expert/best.ckpt", "validate expert/best.ckpt"]
    assert {r.data.tags["regnet.ckpt_path"] for r in found} == {str(ckpt)}
    (predicted,) = [r for r in found if r.data.tags["regnet.subcommand"] == "predict"]
    assert "predictions.csv" in {a.path for a in client.list_artifacts(predicted.info.run_id)}


def test_a_fit_started_from_rgb_weights_resumes_without_the_file_regression(tiny_synthetic_root, tmp_path,
                                                                            monkeypatch):
    """The checkpoint holds the trained RGB stream, yet the resume read model.rgb_weights again: once the file was
    moved it failed ("file not found"), and leaving the option out was refused as another model."""
    from regnet_pl.pretext import DepthPretext

    monkeypatch.chdir(tmp_path)
    weights = tmp_path / "rgb.pt"
    torch.save(DepthPretext((74, 245), width=0.125).rgb_weights(), weights)
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps=2",
                                    f"--model.rgb_weights={weights}")]) == 0
    weights.unlink()
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps=4",
                                    f"--model.rgb_weights={weights}", "--ckpt_path", "last")]) == 0
    state = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)
    assert state["global_step"] == 4 and state["hyper_parameters"]["rgb_weights"] == str(weights)
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    (run,) = client.search_runs([client.get_experiment_by_name("regnet").experiment_id])  # logged on in one run
    assert run.data.params["rgb_weights"] == str(weights)
    # the parameter names a file a later pretrain-rgb may overwrite: the tag holds what the stream started from
    assert run.data.tags["regnet.rgb_weights_sha256"] == digest
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps=6", "--ckpt_path",
                                    "last")]) == 0  # without the option: the checkpoint's stream either way


def test_print_config_with_a_checkpoint_says_the_checkpoint_replaces_the_model_settings_regression(capsys):
    """validate --ckpt_path Q5 --print_config printed the configs' dual_quaternion 20°, and then ran the
    checkpoint's quaternion 5° without a word."""
    with pytest.raises(SystemExit):
        main(["validate", "--config", str(REPO / "conf" / "smoke.yaml"), "--ckpt_path", "q5.ckpt", "--print_config"])
    assert "note: --print_config shows the configs' model settings; the checkpoint's replace them when validate" \
        in capsys.readouterr().err


def test_moving_an_earlier_training_aside_takes_only_its_checkpoints_and_spares_hpc_resumes_regression(
        tiny_synthetic_root, tmp_path, monkeypatch):
    """Review of the change that moves an earlier training's checkpoints aside: `--checkpoint.dirpath=.` renamed the
    whole working directory, and `--ckpt_path hpc` (a requeued Slurm job's resume) moved its own checkpoints."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    (work / "notes.txt").write_text("mine\n")
    torch.save({"old": 1}, work / "old.ckpt")
    args = [a for a in smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps=2")]
    args[args.index("--checkpoint.dirpath") + 1] = "."
    assert main(["fit", *args]) == 0
    assert (work / "notes.txt").read_text() == "mine\n" and (work / "best.ckpt").is_file()
    (kept,) = tmp_path.glob("work-before-*")
    assert sorted(p.name for p in kept.iterdir()) == ["old.ckpt"]
    # hpc: Lightning restores hpc_ckpt_*.ckpt from default_root_dir; the folder's checkpoints are this training's
    root = tmp_path / "root"
    root.mkdir()
    shutil.copy(work / "last.ckpt", root / "hpc_ckpt_1.ckpt")
    assert main(["fit", *args, f"--trainer.default_root_dir={root}", "--trainer.max_steps=3", "--ckpt_path",
                 "hpc"]) == 0
    assert len(list(tmp_path.glob("work-before-*"))) == 1


def test_validate_and_predict_of_a_checkpoint_whose_rgb_weights_file_is_gone_regression(
        smoke_expert_ckpt, tiny_synthetic_root, tmp_path, monkeypatch, capsys):
    """The checkpoint's hyperparameters named a model.rgb_weights file since deleted: validate/test/predict failed
    ("weights file not found"), though the checkpoint holds the trained stream; predict of a checkpoint outside a
    checkpoints/ folder wrote its predictions.csv into the folder above."""
    monkeypatch.chdir(tmp_path)
    state = torch.load(smoke_expert_ckpt, weights_only=False)
    state["hyper_parameters"]["rgb_weights"] = str(tmp_path / "gone.pt")
    models = tmp_path / "models"
    models.mkdir()
    torch.save(state, models / "e1.ckpt")
    for command in ("validate", "predict"):
        assert main([command, *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path",
                                          str(models / "e1.ckpt"))]) == 0, capsys.readouterr().err
    assert (models / "predictions.csv").is_file() and not (tmp_path / "predictions.csv").exists()


def test_cascade_run_takes_a_calibration_the_loaders_take(monkeypatch):
    """check_rigid at float64's 1e-6 refused a calib.yaml rotation rounded to 4 decimals (|R Rᵀ − I| ≈ 1e-4), which
    every loader accepts: `regnet calibrate` and `regnet evaluate` stopped on "T_init is not a rigid transform"."""
    from regnet_pl.cascade import Cascade, Expert, Preprocessing

    prep = Preprocessing((370, 1224), 0.2, 3, 1.0)
    cascade = Cascade([Expert.from_model(RegNet(input_size=prep.network_size((370, 1224)), width=0.125).eval(),
                                         prep)])
    T = torch.tensor([[0.0, -1, 0, 0.05], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1]], dtype=torch.float64)
    T[:3, :3] = (T[:3, :3] @ torch.tensor([[0.9553, -0.2955, 0], [0.2955, 0.9553, 0], [0, 0, 1.0]],
                                          dtype=torch.float64)).round(decimals=4)
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(5, 30, 2000), rng.uniform(-5, 5, 2000), rng.uniform(-1, 1, 2000),
                              np.ones(2000)]).astype(np.float32)
    K = np.array([[700.0, 0, 612], [0, 700.0, 185], [0, 0, 1]])
    image = np.zeros((370, 1224, 3), np.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few points in view: not what is tested
        assert cascade.run([image], [points], K, T).final.shape == (1, 4, 4)


def test_a_tracking_server_lost_mid_run_is_one_line_and_said_once_per_ddp_run_regression(monkeypatch, capsys):
    """A server killed during a fit gave ~9 minutes of silence and a 272-line traceback; a DDP run's bad setting was
    printed by every rank."""
    from mlflow.exceptions import MlflowException

    from regnet_pl import training

    def lost(argv):
        raise MlflowException("API request to http://u:pw@127.0.0.1:5057/api/2.0/mlflow/runs/log-batch failed with "
                              "exception HTTPConnectionPool(host='127.0.0.1', port=5057): Max retries exceeded\nmore")

    monkeypatch.setattr(training, "run_lightning_cli", lost)
    assert main(["fit"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("regnet fit: error: MLflow: API request to http://u:***@127.0.0.1:5057/") and err.count(
        "\n") == 1 and "pw" not in err
    assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "3"  # regnet's default, where none is set

    def bad(argv):
        RegNet(width=-1.0)  # a setting regnet refuses

    monkeypatch.setattr(training, "run_lightning_cli", bad)
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("RANK", "1")
    assert main(["fit"]) == 2
    assert capsys.readouterr().err == ""  # rank 0 says it


def test_an_error_of_one_rank_only_is_said_by_that_rank_regression(monkeypatch, capsys, tmp_path):
    """A frame only rank 1 loaded failed it in silence: its one line was left to rank 0, which saw only its peer's
    closed connection (a 90-line gloo traceback saying "check the logs of the remote worker", which were empty)."""
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    from regnet_pl import training
    from regnet_pl.data.files import load_rgb

    bad = tmp_path / "0000000001.png"
    bad.write_bytes(b"not a png")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: True)  # the ranks train together

    def unreadable(argv):
        load_rgb(bad, (4, 4), "test")

    monkeypatch.setattr(training, "run_lightning_cli", unreadable)
    assert main(["fit"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"[rank: 1] regnet fit: error: {bad}: unreadable image") and err.count("\n") == 1

    def setting(argv):  # a trainer setting every rank refuses alike: rank 0 says it
        raise MisconfigurationException("`val_check_interval` (9) must be less than the number of training batches")

    monkeypatch.setattr(training, "run_lightning_cli", setting)
    assert main(["fit"]) == 2
    assert capsys.readouterr().err == ""


def test_an_error_every_rank_meets_in_training_is_said_once_regression(monkeypatch, capsys):
    """A setting refused after the ranks joined (model.norm_eval_fraction without trainer.max_steps, checked in
    on_train_start) was said by rank 0 and again by every other rank ("[rank: 1] regnet fit: error: ..."): only an
    error of the rank's own data (a frame, a file) is the rank's to say."""
    from regnet_pl import training
    from regnet_pl.models.regnet import RegNet

    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: True)  # the ranks train together

    def refused(argv):  # a ValueError of regnet_pl's own checks, met alike by every rank
        RegNet(norm_eval_fraction=0.2)

    monkeypatch.setattr(training, "run_lightning_cli", refused)
    assert main(["fit"]) == 2
    assert capsys.readouterr().err == ""  # rank 0 says it


@pytest.mark.slow  # two gloo processes
def test_a_ddp_fit_names_the_frame_that_failed_a_non_zero_rank_regression(tmp_path):
    from regnet_pl.data.synthetic import generate

    generate(tmp_path / "data", drives=2, frames=4, seed=0, progress=False)
    # validation gives rank 1 the odd frames of the val drive (shuffle off)
    bad = tmp_path / "data" / "2011_09_26" / "2011_09_26_drive_0002_sync" / "image_02" / "data" / "0000000001.png"
    # a sound header (training reads every image's header before the ranks join) and truncated pixels
    bad.write_bytes(bad.read_bytes()[:200])
    cmd = [sys.executable, "-m", "regnet_pl", "fit", "--config", str(REPO / "conf" / "smoke.yaml"),
           f"--data.root={tmp_path / 'data'}", f"--checkpoint.dirpath={tmp_path / 'ckpt'}", "--trainer.logger=false",
           "--trainer.max_steps=2", "--trainer.enable_progress_bar=false", "--trainer.strategy=ddp",
           "--trainer.accelerator=cpu", "--trainer.devices=2"]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         env={k: v for k, v in os.environ.items() if k != "REGNET_DEBUG"})
    assert out.returncode != 0
    assert f"[rank: 1] regnet fit: error: {bad}: unreadable image" in out.stderr, out.stderr[-3000:]


@pytest.mark.slow  # two gloo processes
def test_a_ddp_fit_sent_sigterm_stops_instead_of_hanging_regression(tmp_path):
    """Lightning 2.6's SIGTERM handler broadcast from inside the handler: a DDP fit sent SIGTERM (Slurm's preemption,
    docker stop) printed "[rank: 0] Received SIGTERM" and hung on both ranks, still after 10 minutes."""
    import signal
    import time

    from regnet_pl.data.synthetic import generate

    generate(tmp_path / "data", drives=2, frames=8, seed=0, progress=False)
    cmd = [sys.executable, "-m", "regnet_pl", "fit", "--config", str(REPO / "conf" / "smoke.yaml"),
           f"--data.root={tmp_path / 'data'}", f"--checkpoint.dirpath={tmp_path / 'ckpt'}", "--trainer.logger=false",
           "--trainer.max_steps=100000", "--trainer.val_check_interval=2", "--trainer.check_val_every_n_epoch=null",
           "--trainer.enable_progress_bar=false", "--trainer.strategy=ddp", "--trainer.accelerator=cpu",
           "--trainer.devices=2"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (tmp_path / "ckpt" / "last.ckpt").is_file():  # the ranks train together
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)  # to rank 0, as a scheduler does
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:  # hung: rank 0 and the rank it started
            subprocess.run(["pkill", "-KILL", "-P", str(proc.pid)], check=False)
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143, out[-3000:]
    assert "regnet fit: stopped by SIGTERM" in out


def test_ddp_spawn_processes_print_no_leafspec_warning_regression(monkeypatch):
    """ddp_spawn's processes start a fresh interpreter, without quiet_lightning's filter: each printed torch's
    LeafSpec FutureWarning. The filter now reaches them through PYTHONWARNINGS, and the user's entries stay."""
    from regnet_pl.training import quiet_lightning

    monkeypatch.setenv("PYTHONWARNINGS", "ignore::DeprecationWarning")
    child = [sys.executable, "-c", "import warnings; warnings.warn('`isinstance(treespec, LeafSpec)` is deprecated, "
             "use x', FutureWarning); warnings.warn('other', FutureWarning); warnings.warn('d', DeprecationWarning)"]
    with quiet_lightning():
        err = subprocess.run(child, capture_output=True, text=True, check=True).stderr
    assert "LeafSpec" not in err and "other" in err and "DeprecationWarning" not in err
    assert os.environ["PYTHONWARNINGS"] == "ignore::DeprecationWarning"
    monkeypatch.delenv("PYTHONWARNINGS")
    with quiet_lightning():
        pass
    assert "PYTHONWARNINGS" not in os.environ


def test_lightning_fit_names_itself_in_its_errors_regression(tiny_synthetic_root, tmp_path, monkeypatch, capsys):
    """`lightning fit --config …` (the design card's spelling) ended its errors with `regnet fit: error: …`."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [str(tmp_path / "venv" / "bin" / "lightning"), "fit"])
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--optimizer=torch.optim.SGD")]) == 2
    assert capsys.readouterr().err.startswith("lightning fit: error: --optimizer: RegNet trains with its own Adam")
    with pytest.raises(SystemExit):
        main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_stpes", "3")])
    err = capsys.readouterr().err
    assert "lightning fit: error: " in err and err.endswith("(lightning fit --help lists the options)\n")
    assert main(["--help"]) == 0
    assert capsys.readouterr().out.startswith("usage: lightning <command> [options]    (lightning --version")


def test_predict_never_writes_into_its_test_drives_regression(smoke_expert_ckpt, tiny_synthetic_root, tmp_path,
                                                              monkeypatch, capsys):
    """`--trainer.callbacks.path=<drive>/../calib_velo_to_cam.txt` wrote the CSV over the drive's calibration."""
    monkeypatch.chdir(tmp_path)
    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic_root, data)
    calib = next(data.glob("*/calib_velo_to_cam.txt"))
    before = calib.read_bytes()
    argv = ["predict", *smoke_args(data, tmp_path, "--ckpt_path", str(smoke_expert_ckpt),
                                   "--trainer.callbacks+=regnet_pl.training.WritePredictions",
                                   f"--trainer.callbacks.path={calib}")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == (f"regnet predict: error: predictions {calib}: is the input file {calib}; choose "
                                    "another path")
    assert calib.read_bytes() == before
    # regression: a perturbation file named with placeholders (conf/synthetic.yaml's way) was written over
    perturbations = data / "test_p.csv"
    argv = ["predict", *smoke_args(data, tmp_path, "--ckpt_path", str(smoke_expert_ckpt),
                                   "--data.test_perturbations={root}/test_p.csv",
                                   "--trainer.callbacks+=regnet_pl.training.WritePredictions",
                                   f"--trainer.callbacks.path={perturbations}")]
    assert main(argv) == 2
    assert capsys.readouterr().err.splitlines()[-1].endswith(f"is the input file {perturbations}; choose another path")
    assert not perturbations.read_text().startswith("frame_id,")  # the perturbations, not the predictions


def test_resuming_from_best_writes_over_last_ckpt_and_a_dev_run_leaves_the_checkpoints_regression(
        tiny_synthetic_root, tmp_path, monkeypatch):
    """Resumed from best.ckpt, Lightning wrote last-v1.ckpt and `--ckpt_path last` went back to the older step; and
    `--trainer.fast_dev_run true` moved the fit's checkpoints aside and wrote a one-step last.ckpt."""
    monkeypatch.chdir(tmp_path)
    load = lambda name: torch.load(tmp_path / "ckpt" / name, map_location="cpu", weights_only=False)  # noqa: E731
    args = ("--checkpoint.monitor=step", "--checkpoint.mode=max", "--trainer.logger=false")  # best.ckpt: the last step
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *args)]) == 0
    assert load("best.ckpt")["global_step"] == load("last.ckpt")["global_step"] == 4
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *args, "--ckpt_path", "best",
                                    "--trainer.max_steps", "6")]) == 0
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["best.ckpt", "last.ckpt"]
    assert load("last.ckpt")["global_step"] == 6
    before = {p.name: p.read_bytes() for p in (tmp_path / "ckpt").iterdir()}
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *args, "--trainer.fast_dev_run", "true")]) == 0
    assert {p.name: p.read_bytes() for p in (tmp_path / "ckpt").iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("ckpt")) == ["ckpt"]


def test_a_model_option_the_checkpoint_replaces_is_said_regression(smoke_expert_ckpt, tiny_synthetic_root, tmp_path,
                                                                   monkeypatch):
    """`test --model.max_rotation_deg 5` scored the trained 20° expert as before, without a word."""
    monkeypatch.chdir(tmp_path)
    for extra, said in [((), []),
                        (("--model.max_rotation_deg", "5", "--model.lr", "0.5"),
                         [f"--ckpt_path {smoke_expert_ckpt}: test runs the trained network with its own settings, "
                          "not model.max_rotation_deg=5.0 (the checkpoint's 20.0)"])]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert main(["test", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", str(smoke_expert_ckpt),
                                             *extra)]) == 0
        assert [str(w.message) for w in caught if "its own settings" in str(w.message)] == said


def test_a_full_disk_leaves_the_checkpoints_whole_and_says_where_regression(tiny_synthetic_root, tmp_path, monkeypatch,
                                                                            capsys):
    """Lightning staged checkpoints in the system's temp folder and moved them across file systems (a copy): a full
    disk left a truncated best.ckpt, and would have cut a good last.ckpt on a resume."""
    import errno

    from regnet_pl.data import files

    monkeypatch.chdir(tmp_path)
    args = ("--trainer.logger=false",)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *args)]) == 0
    before = {p.name: p.read_bytes() for p in (tmp_path / "ckpt").iterdir()}

    fsync = files.os.fsync

    def full(fd: int) -> None:
        # the checkpoints' writes only: config.yaml, written first, would fail alike with its own name
        if ".ckpt" not in os.readlink(f"/proc/self/fd/{fd}"):
            return fsync(fd)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, *args, "--ckpt_path", "last",
                                    "--trainer.max_steps", "6")]) == 2
    err = capsys.readouterr().err.splitlines()[-1]
    assert err.startswith("regnet fit: error: [Errno 28] No space left on device: ") and ".ckpt" in err, err
    assert {p.name: p.read_bytes() for p in (tmp_path / "ckpt").iterdir()} == before  # no temporary file either


def test_max_steps_0_is_refused_before_the_checkpoints_are_moved_regression(tiny_synthetic_root, tmp_path,
                                                                         monkeypatch, capsys):
    """Lightning stopped at once, exit 0, after the earlier checkpoints were moved aside and none written."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "best.ckpt").write_bytes(b"an earlier fit's")
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps", "0")]) == 2
    assert capsys.readouterr().err.splitlines()[-1] == \
        "regnet fit: error: trainer.max_steps: 0 trains nothing (-1 for no limit)"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("ckpt")] == ["ckpt"]


def test_a_fit_logging_into_a_run_made_beforehand_records_the_checkout_and_versions_regression(
        smoke_expert_ckpt, tiny_synthetic_root, tmp_path, monkeypatch):
    """A run made before the fit (regnet experts' experts, a sweep's trials) and given by id had no git commit, and
    no run named the library versions or uncommitted changes."""
    from regnet_pl.tracking import provenance_tags

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    run_id = client.create_run(client.create_experiment("given")).info.run_id
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--trainer.max_steps=1",
                                    "--trainer.logger.init_args.run_id", run_id)]) == 0
    assert main(["validate", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", str(smoke_expert_ckpt),
                                         "--checkpoint.dirpath", str(smoke_expert_ckpt.parent))]) == 0
    validated = client.search_runs([client.get_experiment_by_name("regnet").experiment_id])
    for run in [client.get_run(run_id), *validated]:
        assert provenance_tags().items() <= run.data.tags.items()


def test_a_fit_resumed_on_another_thread_count_says_so_and_records_both_regression(tiny_synthetic_root, tmp_path,
                                                                                   monkeypatch):
    """The resumed run was tagged with the last count only, and its weights matched neither count's run."""
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path)]) == 0
    torch.set_num_threads(threads + 1)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert main(["fit", *smoke_args(tiny_synthetic_root, tmp_path, "--ckpt_path", "last",
                                            "--trainer.max_steps", "6")]) == 0
    finally:
        torch.set_num_threads(threads)
    assert [str(w.message) for w in caught if "torch threads" in str(w.message)] == [
        f"this fit goes on on {threads + 1} torch threads, its run began on {threads}: its weights will match no "
        "uninterrupted run (--threads / OMP_NUM_THREADS as before)"]
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    (run,) = client.search_runs([client.get_experiment_by_name("regnet").experiment_id])
    assert run.data.tags["regnet.torch_threads"] == f"{threads}, then {threads + 1}"


def test_a_last_ckpt_linked_to_best_ckpt_is_replaced_not_written_through_regression(tmp_path):
    """With checkpoint.save_last: link, a resumed fit wrote its last.ckpt through the link into best.ckpt."""
    from regnet_pl.training import AtomicCheckpointIO

    best, last = tmp_path / "best.ckpt", tmp_path / "last.ckpt"
    torch.save({"global_step": 4}, best)
    last.symlink_to(best.name)
    AtomicCheckpointIO().save_checkpoint({"global_step": 6}, last)
    assert not last.is_symlink() and torch.load(last)["global_step"] == 6 and torch.load(best)["global_step"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.ckpt", "last.ckpt"]


def test_a_fit_started_from_another_checkpoint_resumes_from_its_own_not_the_start_regression(
        smoke_expert_ckpt, tiny_synthetic_root, tmp_path, monkeypatch):
    """A fit started with InitFromCheckpoint (README: "To train a new range from an expert's weights"), resumed with
    `--ckpt_path last` added to its command, loaded the start checkpoint's weights over the restored ones at fit
    start: it trained on from step 0's weights at the resumed step and optimizer, without a word."""
    start = ["--trainer.callbacks+=regnet_pl.experts.InitFromCheckpoint",
             f"--trainer.callbacks.path={smoke_expert_ckpt}", "--trainer.logger=false",
             "--trainer.enable_progress_bar=false"]
    args = ["fit", "--config", str(REPO / "conf" / "smoke.yaml"), "--data.root", str(tiny_synthetic_root),
            "--checkpoint.dirpath", str(tmp_path / "ckpt"), *start]
    run_lightning_cli([*args, "--trainer.max_steps=2"])
    saved = torch.load(tmp_path / "ckpt" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    began = torch.load(smoke_expert_ckpt, map_location="cpu", weights_only=False)["state_dict"]
    seen = {}
    original = RegNet.on_train_start

    def on_train_start(self: RegNet) -> None:
        seen.update({f"network.{k}": v.detach().clone() for k, v in self.network.state_dict().items()})
        original(self)

    monkeypatch.setattr(RegNet, "on_train_start", on_train_start)
    run_lightning_cli([*args, "--trainer.max_steps=3", "--ckpt_path=last"])
    assert seen and [k for k in seen if not torch.equal(seen[k], saved[k])] == []  # the resumed weights
    assert any(not torch.equal(seen[k], began[k]) for k in seen)  # not the start's again


def test_a_config_yaml_given_to_fit_is_never_written_over_by_the_resolved_config_regression(
        tiny_synthetic_root, tmp_path, monkeypatch, capsys):
    """`regnet fit --config config.yaml --checkpoint.dirpath checkpoints` replaced the user's config.yaml with the
    resolved config written beside the checkpoints folder (its comments and layout gone); a second fit first moved it
    into checkpoints-before-*/."""
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "config.yaml"
    config.write_text("# my rig's settings\n" + (REPO / "conf" / "smoke.yaml").read_text())
    before = config.read_bytes()
    assert main(["fit", "--config", "config.yaml", "--data.root", str(tiny_synthetic_root), "--checkpoint.dirpath",
                 "checkpoints", "--trainer.logger=false", "--trainer.max_steps=1"]) == 2
    assert capsys.readouterr().err.endswith(
        f"regnet fit: error: checkpoint.dirpath {tmp_path / 'checkpoints'}: the fit writes its resolved config to "
        f"{config}, which is the --config file config.yaml; give the checkpoints a folder of their own "
        "(e.g. runs/<name>/checkpoints)\n")
    assert config.read_bytes() == before and not list(tmp_path.glob("checkpoints*/*"))
    # a fit's own saved config.yaml (LightningCLI's header) goes on in its folder: a resume from it is the same fit
    run = tmp_path / "run"
    assert main(["fit", "--config", "config.yaml", "--data.root", str(tiny_synthetic_root), "--checkpoint.dirpath",
                 str(run / "checkpoints"), "--trainer.logger=false", "--trainer.max_steps=1"]) == 0
    assert main(["fit", "--config", str(run / "config.yaml"), "--ckpt_path", "last", "--trainer.max_steps=2"]) == 0
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 2
