"""MLflow tracking defaults, the check that a store opens, and the hint that says how to open a store."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from regnet_pl import tracking
from regnet_pl.tracking import (
    DEFAULT_TRACKING_URI,
    check_tracking_uri,
    check_uri_form,
    git_state,
    provenance,
    provenance_tags,
    redact,
    ui_hint,
)

REPO = Path(__file__).resolve().parents[1]


def test_make_ui_is_offered_for_the_default_store_only_regression():
    # regression: `regnet demo` / `evaluate` with another tracking URI said "open it with `make ui`",
    # which serves sqlite:///mlflow.db and showed none of that run
    assert "make ui" in ui_hint(DEFAULT_TRACKING_URI)
    hint = ui_hint("sqlite:///runs/demo_trial.db")
    assert "make ui" not in hint and "mlflow ui --backend-store-uri sqlite:///runs/demo_trial.db" in hint


def test_a_tracking_server_is_opened_in_a_browser_without_its_password():
    hint = ui_hint("https://user:secret@mlflow.example.org")
    assert hint == "open https://user:***@mlflow.example.org in a browser"
    assert "secret" not in ui_hint("postgresql://user:secret@db:5432/mlflow")


def test_redact_keeps_urls_without_a_password():
    for url in ("sqlite:///mlflow.db", "http://127.0.0.1:5000", "postgresql://user@host/db"):
        assert redact(url) == url


def test_redact_finds_every_password_form_also_inside_a_text_regression():
    # an empty user name and a password query parameter kept their password; a dumped config is redacted too
    assert redact("postgresql://:secret@db/optuna") == "postgresql://:***@db/optuna"
    assert redact("postgresql://db/optuna?user=me&password=secret&sslmode=require") == (
        "postgresql://db/optuna?user=me&password=***&sslmode=require")
    text = "logger:\n  tracking_uri: http://alice:s3cret@127.0.0.1:9\nemail: a@b.org\nurl: http://h:5000/x@y\n"
    assert redact(text) == text.replace("s3cret", "***")


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens once it is closed


def test_an_unreachable_tracking_server_is_refused_at_once_regression():
    """`regnet evaluate --tracking-uri http://127.0.0.1:9/` printed nothing for minutes: MLflow's client retries
    a refused connection with back-off (found by a README walkthrough)."""
    uri = f"http://user:secret@127.0.0.1:{_closed_port()}/"
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"--tracking-uri http://user:\*\*\*@127\.0\.0\.1:\d+/: no MLflow tracking "
                                         r"server answers there \(.*refused.*\); start one"):
        check_tracking_uri(uri)
    assert time.perf_counter() - t0 < 5


def test_a_server_that_answers_with_an_http_error_is_left_to_mlflow(monkeypatch):
    """A proxy's 401 means the server is there: MLflow's own request then says what it wants."""
    calls = []

    def answer(url, timeout):
        calls.append(url)
        raise urllib.error.HTTPError(url, 401, "Unauthorized", {}, None)

    monkeypatch.setattr(urllib.request, "urlopen", answer)
    monkeypatch.setattr("mlflow.MlflowClient.search_experiments", lambda self, **kw: [])
    check_tracking_uri("https://mlflow.example.com/")
    assert calls == ["https://mlflow.example.com/health"]


def test_a_server_behind_a_certificate_urllib_refuses_is_left_to_mlflow(monkeypatch):
    """A self-signed certificate is for MLflow's own TLS settings (MLFLOW_TRACKING_INSECURE_TLS), not a dead server."""
    import ssl

    def answer(url, timeout):
        raise urllib.error.URLError(ssl.SSLCertVerificationError("self-signed certificate"))

    monkeypatch.setattr(urllib.request, "urlopen", answer)
    monkeypatch.setattr("mlflow.MlflowClient.search_experiments", lambda self, **kw: [])
    check_tracking_uri("https://mlflow.internal/")


@pytest.mark.parametrize("uri, suggested", [("/data/runs/mlflow.db", "sqlite:////data/runs/mlflow.db"),
                                            ("mlruns", f"sqlite:///{Path('mlruns').absolute() / 'mlflow.db'}"),
                                            ("file:///data/mlruns", "sqlite:////data/mlruns/mlflow.db")])
def test_a_path_for_a_tracking_uri_is_named_with_its_sqlite_uri_regression(uri, suggested, monkeypatch):
    """MLflow refuses its file store: `regnet fit` printed a dozen lines of jsonargparse's Union subtypes."""
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    with pytest.raises(ValueError, match=f"^--tracking-uri {re.escape(uri)}: a path, not a tracking URI .*; give "
                                         f"{re.escape(suggested)} for a local store"):
        check_uri_form(uri)
    for fine in ("sqlite:///mlflow.db", "sqlite:/nowhere/mlflow.db", "postgresql://u@h/db", "https://h:5000",
                 "databricks"):
        check_uri_form(fine)  # the store says what is wrong with these
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    check_uri_form(uri)


def test_secrets_in_any_query_parameter_and_mlflows_own_url_lines_are_hidden_regression(monkeypatch):
    """`?sslpassword=` and tokens were printed and tagged as given, and MLflow's "View run … at:
    http://user:password@host/…" line after every run showed the tracking password."""
    assert redact("postgresql://u@db/optuna?sslpassword=T0p&sslmode=require") == (
        "postgresql://u@db/optuna?sslpassword=***&sslmode=require")
    assert redact("https://h/?access_token=abc&x=1") == "https://h/?access_token=***&x=1"
    monkeypatch.delenv("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", raising=False)
    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout: type("R", (), {"close": lambda self: None})())
    from regnet_pl.tracking import check_tracking_server

    check_tracking_server("https://mlflow.example.com/")
    assert "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT" not in os.environ  # no credentials: MLflow's lines
    check_tracking_server("https://user:secret@mlflow.example.com/")
    assert os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] == "true"


def test_a_store_that_refuses_says_its_status_not_the_last_line_of_an_html_page_regression(monkeypatch):
    """A 401 from a proxy ended as "cannot open the MLflow tracking store (')": the last line of its HTML body."""
    def refuse(self, **kwargs):
        raise RuntimeError("API request to https://h/api/2.0/mlflow/experiments/search failed with code 401 != 200"
                           "\n<html>\n<body>Unauthorized</body>\n')")

    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout: type("R", (), {"close": lambda self: None})())
    monkeypatch.setattr("mlflow.MlflowClient.search_experiments", refuse)
    with pytest.raises(ValueError, match=r"cannot open the MLflow tracking store \(API request to .* failed with "
                                         r"code 401 != 200\)$"):
        check_tracking_uri("https://user:pw@h/")


def _git(folder: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(folder), "-c", "user.name=t", "-c", "user.email=t@t", *args],
                          check=True, capture_output=True, text=True).stdout.strip()


def test_the_git_state_is_the_checkouts_commit_and_its_uncommitted_changes_regression(tmp_path, monkeypatch):
    """No run but a plain fit named a commit, and none said whether the tree had uncommitted changes."""
    package = tmp_path / "src" / "pkg"
    package.mkdir(parents=True)
    (package / "mod.py").write_text("x = 1\n")
    (tmp_path / ".gitignore").write_text("venv/\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "one")
    head = _git(tmp_path, "rev-parse", "HEAD")
    assert git_state(package) == (head, False)
    (package / "new.py").write_text("")  # untracked: not part of what ran from the commit's files
    assert git_state(package) == (head, False)
    (tmp_path / ".gitignore").write_text("venv/\nother/\n")  # a tracked file anywhere in the checkout
    assert git_state(package) == (head, True)
    installed = tmp_path / "venv" / "pkg"  # an installed copy in an ignored folder is not the checkout's
    installed.mkdir(parents=True)
    assert git_state(installed) == ("unknown", "unknown")
    assert git_state(tmp_path.parent) == ("unknown", "unknown")
    monkeypatch.setenv("PATH", str(tmp_path / "no-git-here"))
    assert git_state(package) == ("unknown", "unknown")


def test_every_record_gets_the_version_commit_and_library_versions_once_per_process_regression(monkeypatch):
    """No run or result file recorded the library versions; the git state is looked up once, not per run."""
    import torch

    calls = []
    run = subprocess.run
    monkeypatch.setattr(tracking.subprocess, "run", lambda *a, **k: calls.append(a) or run(*a, **k))
    tracking._provenance.cache_clear()
    try:
        found = provenance()
        assert provenance() == found and provenance_tags() and calls and len(calls) <= 3
    finally:
        tracking._provenance.cache_clear()
    assert found["git_commit"] == _git(REPO, "rev-parse", "HEAD") and isinstance(found["git_dirty"], bool)
    assert found["versions"]["torch"] == torch.__version__ and set(found["versions"]) == {
        "python", "torch", "lightning", "numpy", "opencv-python-headless", "optuna", "mlflow"}
    tags = provenance_tags()
    assert tags["regnet.git_commit"] == found["git_commit"] and tags["regnet.git_dirty"] in ("true", "false")
    assert f"torch {torch.__version__}," in tags["regnet.versions"] and tags["regnet.version"] == found["regnet_pl"]


def test_opencv_is_named_by_the_distribution_that_provides_cv2_regression(monkeypatch):
    """With opencv-python installed instead of the headless build, `regnet --version` and every record said
    "opencv-python-headless not installed" although cv2 ran."""
    import importlib.metadata

    from regnet_pl.tracking import library_versions

    have = {"opencv-python": "4.10.0.84", "torch": "2.13.0"}

    def version(name):
        if name in have:
            return have[name]
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", version)
    found = library_versions()
    assert found["opencv-python"] == "4.10.0.84" and "opencv-python-headless" not in found
    assert found["numpy"] == "not installed"
    have["opencv-python-headless"] = "4.9.0.80"
    assert library_versions()["opencv-python-headless"] == "4.9.0.80 (also installed: opencv-python 4.10.0.84)"
    have.clear()
    assert library_versions()["opencv-python-headless"] == "not installed"
