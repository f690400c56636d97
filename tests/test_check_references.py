"""scripts/check_references.py's verdicts: identical, equal to float rounding, or different."""
import importlib.util

from recipe_helpers import ROOT

spec = importlib.util.spec_from_file_location("check_references", ROOT / "scripts" / "check_references.py")
check_references = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check_references)
verdict = check_references.verdict


def result(mean: float, successes: int = 390, config: dict | None = None) -> dict:
    return {"levels": {"high": {"success": successes / 400, "avg_step_reward": mean, "se": {"avg_step_reward": 1e-3}}},
            "env_config": config or {"density_range": [0.5, 0.8]}, "checkpoint": "a path that may differ"}


def test_identical_rounding_and_different():
    assert verdict(result(0.8131887536170442), result(0.8131887536170442)) == "identical"
    said = verdict(result(0.8131887536170442), result(0.8131887536170445))  # 2 ulps
    assert said.startswith("equal to rounding (1 floats differ"), said
    assert verdict(result(0.81318875), result(0.81318876)).startswith("differs at levels.high.avg_step_reward")
    assert verdict(result(0.8, successes=389), result(0.8)).startswith("differs at levels.high.success")
    assert verdict(result(0.8, config={"density_range": [0.5, 0.9]}), result(0.8)).startswith(
        "differs at env_config.density_range.1")
    assert verdict(result(0.8), {**result(0.8), "checkpoint": "elsewhere"}) == "identical"  # only levels, env_config


def test_every_evaluated_reference_is_checked():
    runs = check_references.evaluated_runs()
    assert "v1/dsmop/seed0" in runs and "v1/ncr_sac/seed0" in runs
    assert "v1/expert" not in runs and "archive/dsmop_limit0.5_stocksim_seed0" not in runs  # no actor / no results
