"""Oracles for regnet_pl.tracking that mutation testing showed missing: the default store and the checkpoint key
as literals other files rely on, the HTTP defaults, the option each refusal names, the experiment and parent run
checks against a real sqlite store, the provenance records and tags built from a known state, and git_state of a
checkout that has no commit yet."""

from __future__ import annotations

import os
import platform
import re
import subprocess
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from regnet_pl import __version__, tracking
from regnet_pl.tracking import (
    DEFAULT_TRACKING_URI,
    check_tracking_server,
    check_tracking_uri,
    check_uri_form,
    checkpoint_run_id,
    first_line,
    git_state,
    library_versions,
    new_run,
    provenance,
    provenance_line,
    provenance_tags,
    use_http_defaults,
    versions_line,
)

REPO = Path(__file__).resolve().parents[1]


def _unset(monkeypatch: pytest.MonkeyPatch, key: str) -> None:
    """Remove ``key`` from the environment so that the test's own writes to it are undone too."""
    monkeypatch.setenv(key, "")  # records the original state (set or not) for the undo
    monkeypatch.delenv(key)


class _Answer:
    def close(self) -> None:
        pass


def test_the_default_store_is_the_one_make_ui_serves():
    # ui_hint promises `make ui` for exactly this URI: the Makefile's target must open the same store
    assert DEFAULT_TRACKING_URI == "sqlite:///mlflow.db"
    served = re.search(r"mlflow ui --backend-store-uri (\S+)", (REPO / "Makefile").read_text())
    assert served is not None and served.group(1) == DEFAULT_TRACKING_URI


def test_checkpoint_run_id_reads_the_key_fits_write():
    # the key is part of every checkpoint on disk: a renamed one loses the fit run of all existing checkpoints
    assert checkpoint_run_id({"regnet_mlflow_run": {"run_id": "f00d", "experiment": "regnet"}}) == "f00d"
    assert checkpoint_run_id({"regnet_mlflow_run": {"experiment": "regnet"}}) is None
    assert checkpoint_run_id({"regnet_mlflow_run": "f00d"}) is None  # not a record
    assert checkpoint_run_id({"state_dict": {}}) is None


def test_http_defaults_are_set_only_where_the_user_set_none(monkeypatch):
    for key in ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT"):
        _unset(monkeypatch, key)
    use_http_defaults()
    # MLflow's own 7 retries and 120 s kept a fit silent for minutes after its server went away
    assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "3"
    assert os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] == "20"
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "9")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "300")
    use_http_defaults()
    assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "9"
    assert os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] == "300"


def test_a_token_in_the_query_also_hides_mlflows_url_lines(monkeypatch):
    _unset(monkeypatch, "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT")
    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout: _Answer())
    check_tracking_server("https://mlflow.example.com/?access_token=abc")
    assert os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] == "true"


def test_the_probe_asks_the_health_endpoint_without_credentials_within_ten_seconds(monkeypatch):
    calls = []
    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout: calls.append((url, timeout)) or _Answer())
    check_tracking_server("http://user:secret@mlflow.example.com:5000/prefix/")
    # without a timeout a silent host (a firewall that drops packets) hangs the command
    assert calls == [("http://mlflow.example.com:5000/prefix/health", 10.0)]


def test_an_unreachable_server_names_the_option_and_the_local_default(monkeypatch):
    def refused(url, timeout):
        raise urllib.error.URLError(ConnectionRefusedError(111, "Connection refused"))

    monkeypatch.setattr(urllib.request, "urlopen", refused)
    with pytest.raises(ValueError) as err:
        check_tracking_server("http://127.0.0.1:9/", "trainer.logger.init_args.tracking_uri")
    assert str(err.value).startswith("trainer.logger.init_args.tracking_uri http://127.0.0.1:9/: no MLflow tracking")
    assert str(err.value).endswith("leave the option out for the local sqlite:///mlflow.db")


def test_a_path_refusal_names_the_option_it_came_from():
    with pytest.raises(ValueError, match=r"^trainer\.logger\.init_args\.tracking_uri mlruns: a path"):
        check_uri_form("mlruns", "trainer.logger.init_args.tracking_uri")


@pytest.mark.parametrize("uri", ["C:/runs", "C:\\runs\\mlflow.db", "d:runs"])
def test_a_windows_drive_is_a_path_not_a_scheme(uri, monkeypatch):
    """urlsplit reads a drive letter as a one-letter scheme."""
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    with pytest.raises(ValueError, match=f"^--tracking-uri {re.escape(uri)}: a path, not a tracking URI"):
        check_uri_form(uri)


@pytest.mark.parametrize("value", ["True", "TRUE", "true"])
def test_mlflows_file_store_opt_in_is_read_as_mlflow_reads_it(value, monkeypatch):
    # MLflow reads its boolean environment variables case-insensitively
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", value)
    check_uri_form("mlruns")


def test_check_tracking_uri_refuses_a_path_before_opening_a_store(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    with pytest.raises(ValueError, match=r"^--tracking-uri mlruns: a path, not a tracking URI"):
        check_tracking_uri("mlruns")
    assert list(tmp_path.iterdir()) == []  # no file store was made


def test_first_line_is_the_first_non_blank_line_cut_at_the_limit():
    assert first_line(RuntimeError("\n  \n  code 503 != 200  \n<html>\n")) == "code 503 != 200"
    assert first_line(RuntimeError("")) == "RuntimeError"
    assert first_line(RuntimeError("x" * 300)) == "x" * 300
    assert first_line(RuntimeError("x" * 301)) == "x" * 300 + "…"
    assert first_line(RuntimeError("y" * 50), limit=10) == "y" * 10 + "…"


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A sqlite store with an active experiment "live" holding one run, and a deleted one "gone"."""
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path_factory.mktemp('store') / 'mlflow.db'}"
    client = MlflowClient(uri)
    live = client.create_experiment("live")
    client.create_run(live, run_name="parent")
    client.delete_experiment(client.create_experiment("gone"))
    return uri


@pytest.mark.parametrize("name", ["", "   ", "\t"])
def test_an_experiment_of_white_space_only_is_refused(store, name):
    with pytest.raises(ValueError, match=re.escape(f"--experiment: give a name, got {name!r}")):
        check_tracking_uri(store, experiment=name)


def test_only_a_deleted_experiment_is_refused(store):
    with pytest.raises(ValueError, match=f"^--experiment gone: deleted in {re.escape(store)}; restore it"):
        check_tracking_uri(store, experiment="gone")
    check_tracking_uri(store, experiment="live")
    check_tracking_uri(store, experiment="not-yet")  # made when the run is logged


def test_a_parent_run_the_store_lacks_is_refused_one_it_holds_passes(store):
    from mlflow import MlflowClient

    client = MlflowClient(store)
    (run,) = client.search_runs([client.get_experiment_by_name("live").experiment_id])
    check_tracking_uri(store, experiment="live", parent_run_id=run.info.run_id)
    missing = "0" * 32
    with pytest.raises(ValueError, match=f"^--parent-run-id {missing}: no such run in {re.escape(store)}$"):
        check_tracking_uri(store, experiment="live", parent_run_id=missing)


def test_new_run_goes_into_an_existing_experiment_with_provenance_and_own_tags(store):
    from mlflow import MlflowClient

    client = MlflowClient(store)
    first = new_run(client, "runs", "one", {"regnet.kind": "demo"})
    second = new_run(client, "runs", "two", {"mlflow.parentRunId": first})  # the experiment exists now
    experiment = client.get_experiment_by_name("runs").experiment_id
    assert {r.info.run_id for r in client.search_runs([experiment])} == {first, second}
    run = client.get_run(second)
    assert run.info.run_name == "two" and run.data.tags["mlflow.parentRunId"] == first
    assert provenance_tags().items() <= run.data.tags.items()
    assert client.get_run(first).data.tags["regnet.kind"] == "demo"


_KNOWN = {"regnet_pl": "9.9.9", "git_commit": "c0ffee", "git_dirty": True,
          "versions": {"python": "3.11.2", "torch": "2.5.1", "numpy": "2.1.0"}}


def test_versions_line_of_given_versions():
    versions = dict(_KNOWN["versions"])
    assert versions_line(versions) == f"regnet-pl {__version__} (Python 3.11.2; torch 2.5.1, numpy 2.1.0)"
    assert versions == _KNOWN["versions"]  # the caller's mapping is not emptied of "python"


def test_library_versions_names_python_by_its_version_only():
    assert library_versions()["python"] == platform.python_version()


@pytest.mark.parametrize("dirty, tail", [(True, ", with uncommitted changes"), (False, ""),
                                         ("unknown", ", uncommitted changes unknown")])
def test_provenance_line_says_whether_the_checkout_had_changes(dirty, tail):
    found = {**_KNOWN, "git_dirty": dirty}
    assert provenance_line(found) == (f"regnet-pl {__version__} (Python 3.11.2; torch 2.5.1, numpy 2.1.0)\n"
                                      f"git commit c0ffee{tail}")


@pytest.mark.parametrize("dirty, tag", [(True, "true"), (False, "false"), ("unknown", "unknown")])
def test_provenance_tags_of_a_known_state(dirty, tag, monkeypatch):
    monkeypatch.setattr(tracking, "_provenance", lambda: {**_KNOWN, "git_dirty": dirty})
    assert provenance_tags() == {
        "regnet.version": "9.9.9", "regnet.git_commit": "c0ffee", "regnet.git_dirty": tag,
        "regnet.versions": f"regnet-pl {__version__} (Python 3.11.2; torch 2.5.1, numpy 2.1.0)"}


def test_provenance_is_a_copy_the_caller_may_change(monkeypatch):
    cached = {**_KNOWN, "versions": dict(_KNOWN["versions"])}
    monkeypatch.setattr(tracking, "_provenance", lambda: cached)
    found = provenance()
    found["git_commit"] = "changed"
    found["versions"]["torch"] = "changed"
    assert cached == _KNOWN


def _git(folder: Path, *args: str) -> None:
    subprocess.run(["git", "-C", str(folder), *args], check=True, capture_output=True)


def test_a_checkout_without_a_commit_has_an_unknown_commit_not_gits_stdout_regression(tmp_path):
    """`git rev-parse HEAD` fails there yet prints "HEAD" on stdout: a failed git's output is no answer."""
    (tmp_path / "mod.py").write_text("x = 1\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", "mod.py")
    assert git_state(tmp_path) == ("unknown", True)  # the staged file is a change


def test_a_status_git_cannot_give_is_unknown_not_clean(monkeypatch, tmp_path):
    answers = {"ls-files": "mod.py\n", "rev-parse": "c0ffee\n", "status": None}
    monkeypatch.setattr(tracking, "_git", lambda folder, *args: answers[args[0]])
    assert git_state(tmp_path) == ("c0ffee", "unknown")


def test_git_runs_without_optional_locks_and_with_a_timeout(monkeypatch, tmp_path):
    # a status beside the user's own git command took the index lock and made theirs fail
    seen = []
    run = subprocess.run
    monkeypatch.setattr(tracking.subprocess, "run", lambda *a, **k: seen.append(k) or run(*a, **k))
    git_state(tmp_path)
    assert seen and all(k["env"]["GIT_OPTIONAL_LOCKS"] == "0" and k["timeout"] == 5.0 for k in seen)
