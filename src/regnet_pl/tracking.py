"""MLflow tracking defaults shared by training, the cascade files and the commands that report to MLflow."""

from __future__ import annotations

import re

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"


class TrackingError(RuntimeError):
    """Logging to MLflow failed after the work was done (its results are kept elsewhere)."""


# userinfo's password (an empty user too) and a password query parameter; neither can hold an unescaped
# '@', '/', '&' or white space, so the patterns also find URLs inside a longer text (a dumped config)
_PASSWORD_IN_USERINFO = re.compile(r"(://[^:/@\s]*):[^@/\s]*@")
_PASSWORD_IN_QUERY = re.compile(r"([?&](?:password|passwd|pwd)=)[^&\s'\"]*", re.IGNORECASE)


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
