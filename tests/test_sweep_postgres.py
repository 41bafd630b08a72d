"""Two sweep workers on one study in PostgreSQL (the multi-machine setup, on localhost).

The server comes from `.ci/postgres.sh` (``REGNET_TEST_POSTGRES_URL``, default its URL). Outside CI the test
is skipped when no server answers; in CI (``CI`` set) an unreachable server fails it.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import mlflow
import optuna
import pytest
import sqlalchemy
import yaml
from optuna.trial import TrialState

from regnet_pl.data.synthetic.cli import main as synth_main
from regnet_pl.sweep import main, open_storage

REPO = Path(__file__).resolve().parents[1]
URL = os.environ.get("REGNET_TEST_POSTGRES_URL", "postgresql://regnet:regnet@127.0.0.1:5433/regnet_test")


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


@pytest.fixture(scope="module")
def postgres_url() -> str:
    try:
        engine = sqlalchemy.create_engine(URL, connect_args={"connect_timeout": 5})
        with engine.connect() as connection:
            connection.execute(sqlalchemy.text("select 1"))
        engine.dispose()
    except ImportError as err:
        reason = f"no PostgreSQL driver ({err}): pip install -e '.[postgres]'"
    except Exception as err:  # refused, timed out, bad password: no server to test on
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        reason = (f"no PostgreSQL server answers at {URL.split('@')[-1]} ({first}); start one with "
                  f".ci/postgres.sh (as root) or set REGNET_TEST_POSTGRES_URL")
    else:
        return URL
    if _in_ci():
        pytest.fail(f"CI is set, so the server must be there: {reason}")
    pytest.skip(reason)


def test_two_workers_share_one_study(postgres_url, tmp_path, monkeypatch):
    assert synth_main(["--out", str(tmp_path / "data"), "--drives", "2", "--frames", "4", "--seed", "0",
                       "--preset", "tiny", "--quiet"]) == 0
    sweep = yaml.safe_load((REPO / "sweeps" / "smoke.yaml").read_text())
    sweep["fit"]["configs"] = [str(REPO / c) for c in sweep["fit"]["configs"]]
    # longer trials than the smoke study, so that the second worker is up before the first has run them all
    sweep["fit"]["overrides"].update({"data.root": str(tmp_path / "data"), "trainer.max_epochs": 4})
    sweep["pruner"] = {"type": "none"}
    (tmp_path / "pg.yaml").write_text(yaml.safe_dump(sweep))
    study_name = f"pg-{uuid.uuid4().hex[:8]}"
    tracking = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.chdir(tmp_path)
    try:
        assert main(["--config", "pg.yaml", "--storage", postgres_url, "--study-name", study_name,
                     "--workers", "2", "--n-trials", "4", "--tracking-uri", tracking]) == 0
        study = optuna.load_study(study_name=study_name, storage=open_storage(postgres_url))
        finished = [t for t in study.trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
        assert len(finished) == 4
        assert not [t for t in study.trials if t.state == TrialState.RUNNING]
        workers = {t.user_attrs["worker"] for t in finished}
        assert len(workers) == 2, f"both workers ran trials: {workers}"

        client = mlflow.MlflowClient(tracking)
        experiment = client.get_experiment_by_name(study_name)
        found = client.search_runs([experiment.experiment_id])
        (parent,) = [r for r in found if r.data.tags.get("regnet.role") == "study"]
        children = [r for r in found if r.data.tags.get("regnet.role") == "trial"]
        assert {c.info.run_id for c in children} >= {t.user_attrs["mlflow_run_id"] for t in finished}
        assert all(c.data.tags["mlflow.parentRunId"] == parent.info.run_id for c in children)
        assert parent.info.status == "FINISHED"
    finally:
        optuna.delete_study(study_name=study_name, storage=postgres_url)
