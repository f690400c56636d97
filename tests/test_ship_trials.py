"""scripts/ship_trials.py: only finished trials ship, only their four files, and a shipped trial is
never replaced by other contents."""
import importlib.util
import json

from recipe_helpers import ROOT

spec = importlib.util.spec_from_file_location("ship_trials", ROOT / "scripts" / "ship_trials.py")
ship = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ship)


def trial(root, name, status, **files):
    d = root / name
    d.mkdir(parents=True)
    if status is not None:
        (d / "trial.json").write_text(json.dumps({"status": status}))
    for f, text in files.items():
        (d / f.replace("_", ".", 1)).write_text(text)
    return d


def test_finished_trials_ship_their_four_files_and_nothing_else(tmp_path, capsys):
    src, dst = tmp_path / "grid", tmp_path / "shipped"
    trial(src, "A/seed0", "finished", results_json="r", actor_pt="a", metrics_jsonl="m", checkpoint_pt="c")
    trial(src, "A/seed1", None, metrics_jsonl="half")  # running: no trial.json
    trial(src, "B/seed0", "failed", results_json="r")
    assert ship.main([str(src), str(dst)]) == 0
    assert sorted(p.name for p in (dst / "A" / "seed0").iterdir()) == ["actor.pt", "metrics.jsonl", "results.json",
                                                                        "trial.json"]
    assert not (dst / "A" / "seed1").exists() and not (dst / "B").exists()
    assert ship.main([str(src), str(dst)]) == 0 and "already shipped: A/seed0" in capsys.readouterr().out


def test_a_shipped_trial_with_other_contents_is_refused(tmp_path, capsys):
    src, dst = tmp_path / "grid", tmp_path / "shipped"
    trial(src, "A/seed0", "finished", results_json="new")
    trial(dst, "A/seed0", "finished", results_json="old")
    assert ship.main([str(src), str(dst)]) == 1
    assert "REFUSED" in capsys.readouterr().out and (dst / "A" / "seed0" / "results.json").read_text() == "old"
