"""MLflow tracking defaults shared by training, the cascade files and the commands that report to MLflow, and
the provenance (versions, git commit) every run and result file records."""

from __future__ import annotations

import functools
import importlib.metadata
import os
import re
import ssl
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Mapping
from pathlib import Path
from typing import Any

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"

# the key of a checkpoint that holds the MLflow run of the fit that wrote it (training.RecordMLflowRun)
MLFLOW_RUN_KEY = "regnet_mlflow_run"

# the libraries a result depends on, in `regnet --version` and every record's provenance
LIBRARIES = ("torch", "lightning", "numpy", "opencv-python-headless", "optuna", "mlflow")
# cv2 comes from any of these distributions: one installed instead of the headless one is what runs
OPENCV_DISTRIBUTIONS = ("opencv-python-headless", "opencv-python", "opencv-contrib-python-headless",
                        "opencv-contrib-python")
UNKNOWN = "unknown"
# a git on a network file system or a huge checkout must not hold up a command
_GIT_TIMEOUT_S = 5.0


class TrackingError(RuntimeError):
    """Logging to MLflow failed after the work was done (its results are kept elsewhere)."""


# userinfo's password (an empty user too) and a password query parameter; neither can hold an unescaped
# '@', '/', '&' or white space, so the patterns also find URLs inside a longer text (a dumped config)
_PASSWORD_IN_USERINFO = re.compile(r"(://[^:/@\s]*):[^@/\s]*@")
# any query parameter whose name holds one of these: password, sslpassword, access_token, client_secret, …
_PASSWORD_IN_QUERY = re.compile(r"([?&][^=&\s]*(?:password|passwd|pwd|secret|token)[^=&\s]*=)[^&\s'\"]*",
                                re.IGNORECASE)


def redact(text: str) -> str:
    """``text`` (a tracking or storage URL, or a text holding some) without their passwords, for logs, hints,
    tags and the configs saved with a run."""
    return _PASSWORD_IN_QUERY.sub(r"\1***", _PASSWORD_IN_USERINFO.sub(r"\1:***@", text))


def ui_hint(tracking_uri: str) -> str:
    """How to open ``tracking_uri`` in the MLflow UI: ``make ui`` serves the default store only."""
    if tracking_uri == DEFAULT_TRACKING_URI:
        return "open it with `make ui` (http://127.0.0.1:5000)"
    if tracking_uri.startswith(("http://", "https://")):
        return f"open {redact(tracking_uri)} in a browser"
    return f"open it with `mlflow ui --backend-store-uri {redact(tracking_uri)}`"


# MLflow's HTTP client retries a refused connection with back-off for minutes, silently
_PROBE_TIMEOUT_S = 10.0

# MLflow's defaults (7 retries with back-off, a 120 s timeout) kept a fit whose server went away mid-run silent
# for ~9 minutes: about a minute per request now; a user's own settings win
HTTP_DEFAULTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "3", "MLFLOW_HTTP_REQUEST_TIMEOUT": "20"}


def use_http_defaults() -> None:
    """Put :data:`HTTP_DEFAULTS` in the environment where the user has set none."""
    for key, value in HTTP_DEFAULTS.items():
        os.environ.setdefault(key, value)


def _hide_credentials_from_mlflow(tracking_uri: str) -> None:
    # MLflow prints "View run … at: http://user:password@host/…" whenever a run ends (its _log_url): regnet's own
    # lines are redacted, that one is not
    if _PASSWORD_IN_USERINFO.search(tracking_uri) or _PASSWORD_IN_QUERY.search(tracking_uri):
        os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"


def check_tracking_server(tracking_uri: str, option: str = "--tracking-uri") -> None:
    """A tracking server (an http(s) URI) must answer an HTTP request within 10 s, any answer (a proxy's 401 or
    a self-signed certificate too: MLflow's own request then says more); a ValueError naming ``option`` if none
    does. Other URIs pass."""
    if not tracking_uri.startswith(("http://", "https://")):
        return
    _hide_credentials_from_mlflow(tracking_uri)
    url = urllib.parse.urlsplit(tracking_uri)
    # urllib takes user:password@ for part of the host name; the probe needs no credentials
    host = url.netloc.rpartition("@")[2]
    probe = urllib.parse.urlunsplit((url.scheme, host, url.path.rstrip("/") + "/health", "", ""))
    try:
        urllib.request.urlopen(probe, timeout=_PROBE_TIMEOUT_S).close()  # noqa: S310 - http(s) only
    except (urllib.error.HTTPError, ssl.SSLError):
        pass  # it answered; MLflow's own request has the user's TLS settings (MLFLOW_TRACKING_INSECURE_TLS)
    except (urllib.error.URLError, OSError) as err:
        reason = getattr(err, "reason", err)
        if isinstance(reason, ssl.SSLError):
            return
        raise ValueError(f"{option} {redact(tracking_uri)}: no MLflow tracking server answers there ({reason}); "
                         "start one (`mlflow server`) or leave the option out for the local "
                         f"{DEFAULT_TRACKING_URI}") from None


def check_uri_form(tracking_uri: str, option: str = "--tracking-uri") -> None:
    """A folder or file path (MLflow's file store, which MLflow 3 refuses) is a ValueError naming ``option`` and the
    sqlite URI of that file; other URIs pass (the store says what is wrong with them)."""
    scheme = urllib.parse.urlsplit(tracking_uri).scheme
    if (len(scheme) > 1 and scheme != "file") or tracking_uri == "databricks" \
            or os.environ.get("MLFLOW_ALLOW_FILE_STORE", "").lower() == "true":
        return  # a URI of a store (one letter: a Windows drive); the last, MLflow's own opt-in to its file store
    path = Path(urllib.parse.urlsplit(tracking_uri).path if tracking_uri.startswith("file:") else tracking_uri)
    db = path if path.suffix == ".db" else path / "mlflow.db"
    raise ValueError(f"{option} {tracking_uri}: a path, not a tracking URI (MLflow no longer writes file stores); "
                     f"give sqlite:///{db.absolute()} for a local store, or http://HOST:5000 for a server")


def check_tracking_uri(tracking_uri: str, option: str = "--tracking-uri", experiment: str | None = None,
                       parent_run_id: str | None = None) -> None:
    """Open the MLflow tracking store now (a sqlite file is created): a store that cannot be reached is
    refused before the work, not after it (ValueError naming ``option``); a server as
    :func:`check_tracking_server` says. So are an ``experiment`` runs cannot be logged to (no name, or deleted)
    and a ``parent_run_id`` the store does not hold: found when logging, after a whole evaluation, they lost it."""
    check_uri_form(tracking_uri, option)
    check_tracking_server(tracking_uri, option)
    from mlflow import MlflowClient  # mlflow's import takes seconds: only when a store is opened
    from mlflow.exceptions import MlflowException

    try:
        client = MlflowClient(tracking_uri)
        client.search_experiments(max_results=1)
    except Exception as err:  # noqa: BLE001 - MLflow raises many kinds, all mean the same here
        raise ValueError(f"{option} {redact(tracking_uri)}: cannot open the MLflow tracking store "
                         f"({first_line(err)})") from None
    if experiment is None:
        return
    if not isinstance(experiment, str) or not experiment.strip():
        raise ValueError(f"--experiment: give a name, got {experiment!r}")
    found = client.get_experiment_by_name(experiment)
    if found is not None and found.lifecycle_stage == "deleted":
        raise ValueError(f"--experiment {experiment}: deleted in {redact(tracking_uri)}; restore it (the MLflow UI, "
                         "`mlflow experiments restore`) or give another name")
    if parent_run_id is not None:
        try:
            client.get_run(parent_run_id)
        except MlflowException:
            raise ValueError(f"--parent-run-id {parent_run_id}: no such run in {redact(tracking_uri)}") from None


def first_line(err: BaseException, limit: int = 300) -> str:
    """An MLflow error in one line: its first (an HTTP error's status; the last line of an HTML body said ')')."""
    lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
    text = redact(lines[0] if lines else type(err).__name__)
    return text if len(text) <= limit else text[:limit] + "…"


def library_versions() -> dict[str, str]:
    """Python's version and those of :data:`LIBRARIES`, read from the installed metadata: nothing is imported, so
    it answers at once ("not installed" for one that is not). OpenCV is named by the distribution that
    provides cv2 (:data:`OPENCV_DISTRIBUTIONS`)."""

    def installed(name: str) -> str:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    def entry(name: str) -> tuple[str, str]:
        candidates = OPENCV_DISTRIBUTIONS if name == OPENCV_DISTRIBUTIONS[0] else (name,)
        found = [(n, v) for n in candidates if (v := installed(n)) != "not installed"]
        if len(found) > 1:  # they share the cv2 folder: whichever was installed last is what runs
            return found[0][0], f"{found[0][1]} (also installed: " + ", ".join(f"{n} {v}" for n, v in found[1:]) + ")"
        return found[0] if found else (name, "not installed")

    return {"python": sys.version.split()[0], **dict(entry(name) for name in LIBRARIES)}


def versions_line(versions: Mapping[str, str] | None = None) -> str:
    """``regnet-pl 0.1.0 (Python 3.12.3; torch 2.5.1, …)`` of ``versions`` (default :func:`library_versions`):
    what `regnet --version` prints."""
    from regnet_pl import __version__

    versions = dict(versions or library_versions())
    python = versions.pop("python")
    return f"regnet-pl {__version__} (Python {python}; " + ", ".join(f"{n} {v}" for n, v in versions.items()) + ")"


def provenance_line(found: Mapping[str, Any]) -> str:
    """A :func:`provenance` record in two lines: :func:`versions_line`, then ``git commit <sha>`` and whether the
    checkout had uncommitted changes (what `regnet --version` prints; calibrate's report.md joins them)."""
    dirty = {True: ", with uncommitted changes", False: "", UNKNOWN: ", uncommitted changes unknown"}
    return (f"{versions_line(found['versions'])}\ngit commit {found['git_commit']}"
            f"{dirty.get(found['git_dirty'], '')}")


def _git(folder: Path, *args: str) -> str | None:
    """The output of ``git args`` run in ``folder``; None when git is absent, fails or takes over 5 s."""
    try:
        # no optional lock: a status beside the user's own git command must not make theirs fail
        done = subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True,
                              timeout=_GIT_TIMEOUT_S, env={**os.environ, "GIT_OPTIONAL_LOCKS": "0"})
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def git_state(folder: Path) -> tuple[str, bool | str]:
    """(HEAD commit, whether tracked files have uncommitted changes) of the git checkout whose tracked files
    ``folder`` holds; "unknown" for what cannot be told (no git, no checkout, or an installed copy lying
    untracked inside some other repository, e.g. its virtual environment)."""
    if not _git(folder, "ls-files", "--", "."):
        return UNKNOWN, UNKNOWN
    commit = (_git(folder, "rev-parse", "HEAD") or "").strip() or UNKNOWN
    status = _git(folder, "status", "--porcelain", "--untracked-files=no")
    return commit, UNKNOWN if status is None else bool(status.strip())


@functools.cache
def _provenance() -> dict[str, Any]:
    from regnet_pl import __version__

    commit, dirty = git_state(Path(__file__).resolve().parent)
    return {"regnet_pl": __version__, "git_commit": commit, "git_dirty": dirty, "versions": library_versions()}


def provenance() -> dict[str, Any]:
    """What a result was made with, found once per process: regnet-pl's version, the git commit of the source
    tree regnet_pl is imported from and whether it had uncommitted changes (:func:`git_state`), and
    :func:`library_versions`. A copy: the caller may change it."""
    found = _provenance()
    return {**found, "versions": dict(found["versions"])}


def provenance_tags() -> dict[str, str]:
    """:func:`provenance` as the MLflow tags of every run regnet opens."""
    found = _provenance()
    return {"regnet.version": found["regnet_pl"], "regnet.git_commit": found["git_commit"],
            "regnet.git_dirty": str(found["git_dirty"]).lower(), "regnet.versions": versions_line(found["versions"])}


def new_run(client: Any, experiment: str, name: str, tags: Mapping[str, str]) -> str:
    """A new MLflow run ``name`` in ``experiment`` (created when absent) tagged ``tags`` and
    :func:`provenance_tags`; → its id."""
    exp = client.get_experiment_by_name(experiment)
    exp_id = exp.experiment_id if exp else client.create_experiment(experiment)
    return client.create_run(exp_id, run_name=name, tags={**provenance_tags(), **tags}).info.run_id


def checkpoint_run_id(state: Mapping[str, Any]) -> str | None:
    """The MLflow run id of the fit that wrote a checkpoint, from its top-level entries; None if it names none."""
    recorded = state.get(MLFLOW_RUN_KEY)
    return recorded.get("run_id") if isinstance(recorded, Mapping) else None
