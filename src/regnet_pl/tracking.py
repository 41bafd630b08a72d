"""MLflow tracking defaults shared by training, the cascade files and the commands that report to MLflow."""

from __future__ import annotations

import re

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"


class TrackingError(RuntimeError):
    """Logging to MLflow failed after the work was done (its results are kept elsewhere)."""


def redact(url: str) -> str:
    """A tracking or storage URL without its password, for logs, hints and tags."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", url)


def ui_hint(tracking_uri: str) -> str:
    """How to open ``tracking_uri`` in the MLflow UI: ``make ui`` serves the default store only."""
    if tracking_uri == DEFAULT_TRACKING_URI:
        return "open it with `make ui` (http://127.0.0.1:5000)"
    if tracking_uri.startswith(("http://", "https://")):
        return f"open {redact(tracking_uri)} in a browser"
    return f"open it with `mlflow ui --backend-store-uri {redact(tracking_uri)}`"
