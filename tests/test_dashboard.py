"""The W&B side of a run (issue 42): its group, tags and job type, the final evaluation as a
``wandb.Table`` and results.json / metrics.jsonl / actor.pt as an artifact; and the dashboard built
from code (dsmop_torchrl/train/dashboard.py), each of whose panels names a key a real run logs."""
import glob
import json
import os
import subprocess
import sys

import pytest
from recipe_helpers import ROOT

from dsmop_torchrl.grid import Trial
from dsmop_torchrl.train.dashboard import SECTIONS, _panels, dashboard_keys

TINY = ["epochs=2", "collector.frames_per_epoch=128", "collector.workers=1", "logger.video=false", "progress=false",
        "model.critic_hidden=[32]", "model.latent_dim=16", "critic.k_v=1", "eval.episodes=2", "eval.workers=1"]


def test_the_dashboard_lists_each_key_once_and_refuses_an_unknown_panel_kind():
    keys = dashboard_keys()
    assert len(keys) == len(set(keys)) > 20
    assert {f"eval/{lv}/success_rate" for lv in ("low", "medium", "high")} <= set(keys)
    pytest.importorskip("wandb_workspaces")
    with pytest.raises(ValueError, match="kind must be 'line' or 'bar'"):
        _panels([("x", "pie", ["a"])])


def test_the_workspace_and_the_report_build_offline():
    pytest.importorskip("wandb_workspaces")
    from dsmop_torchrl.train.dashboard import build_report, build_workspace

    workspace = build_workspace("someone", "dsmop-torchrl")
    assert [s.name for s in workspace.sections] == list(SECTIONS)
    assert sum(len(s.panels) for s in workspace.sections) == sum(len(p) for p in SECTIONS.values())
    assert len(build_report("someone", "dsmop-torchrl").blocks) == 2 * len(SECTIONS)


def test_a_grid_trial_groups_by_grid_and_method():
    t = Trial("DSMOP-Drive (paper)", "merge_dsmop", 3, ("algo=dsmop_paper",), "/tmp/x", 1, "v1_tables")
    overrides = t.recipe_overrides("new")
    assert "logger.group=v1_tables/DSMOP-Drive_paper" in overrides
    assert "logger.tags=[v1_tables,DSMOP-Drive_paper]" in overrides
    assert overrides.index("logger.group=v1_tables/DSMOP-Drive_paper") < overrides.index("algo=dsmop_paper")


@pytest.mark.slow
def test_a_wandb_run_carries_its_group_tags_table_and_artifact_and_logs_every_dashboard_key(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true", "WANDB_MODE": "offline"}
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "merge_dsmop.py"), *TINY, "logger.backend=wandb",
                           "logger.group=group-x7", "logger.tags=[tag-q3]", "logger.job_type=job-z9",
                           f"output_dir={out}"], capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    logged = set()
    for line in (out / "metrics.jsonl").read_text().splitlines():
        logged |= set(json.loads(line))
    assert [k for k in dashboard_keys() if k not in logged] == []
    # the offline run's records (wandb's binary log stores the strings as they are)
    (record,) = glob.glob(str(out / "wandb" / "offline-run-*" / "run-*.wandb"))
    data = open(record, "rb").read()
    for text in ("group-x7", "tag-q3", "job-z9", "eval/table", "run-results", "group-x7-seed0", "results.json",
                 "metrics.jsonl", "actor.pt"):
        assert text.encode() in data, text
