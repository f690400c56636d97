"""recipes/training_means.py: windowed means of metrics.jsonl, checked against hand values."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "recipes" / "training_means.py"


def write_run(path: Path, rows) -> Path:
    path.mkdir(parents=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_windowed_means_and_the_ncrpg_share(tmp_path):
    rows = [{"epoch": e, "train/episode_cost": float(e), "train/success_rate": 0.5, "policy/branch": float(e % 2)}
            for e in range(6)]
    rows.append({"epoch": 5, "eval/high/success_rate": 0.9})  # the final evaluation's row holds no training keys
    run = write_run(tmp_path / "a", rows)
    out = subprocess.run([sys.executable, str(SCRIPT), f"a run={run}", "--window", "4", "--share-from", "2"],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    assert out[0] == "| epochs | a run |"
    assert out[2] == "| 0-3 | 1.500 / 0.500 |"  # mean of 0, 1, 2, 3
    assert out[3] == "| 4-5 | 4.500 / 0.500 |"
    assert out[4] == "| NCR-PG share, epochs 2-5 | 0.50 |"  # branch 0, 1, 0, 1 over epochs 2-5


def test_a_missing_run_or_a_bad_spec_is_a_usage_error(tmp_path):
    for args in ([f"x={tmp_path / 'none'}"], [str(tmp_path)], [f"x={tmp_path}", "--window", "0"]):
        proc = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)
        assert proc.returncode == 2 and proc.stderr, args
