"""Episode statistics of a collected batch (the training-time counterparts of Table I's metrics)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase


def episode_metrics(batch: TensorDictBase, prefix: str = "train/") -> dict[str, float]:
    """Means over the episodes that finished in ``batch`` (read at their last step).

    ``avg_step_reward`` is each episode's mean per-step utility (episode_reward / length), averaged
    over episodes; ``crash_ratio`` the fraction of finished episodes that ended in an ego crash;
    ``episode_cost`` the mean episodic C_total.  With no finished episode the episode metrics are
    NaN (so a plot shows a gap instead of a fake zero) and ``n_episodes`` is 0; ``step_cost`` and
    ``step_reward`` (per-step means over the whole batch) are always defined.
    """
    nxt = batch.get("next")
    done = nxt.get("done").squeeze(-1)
    out = {
        f"{prefix}n_episodes": float(done.sum()),
        f"{prefix}step_cost": float(nxt.get("cost").sum(-1).mean()),
        f"{prefix}step_reward": float(nxt.get("reward").mean()),
    }
    names = ("success_rate", "crash_ratio", "episode_cost", "avg_step_reward", "episode_length",
             "return_eff", "return_flow", "return_comf")
    if not bool(done.any()):
        out.update({f"{prefix}{n}": float("nan") for n in names})
        return out
    length = nxt.get("step_count")[done].squeeze(-1).to(torch.float64)
    objectives = nxt.get("episode_objectives")[done].to(torch.float64)
    out.update({
        f"{prefix}success_rate": float(nxt.get("is_success")[done].double().mean()),
        f"{prefix}crash_ratio": float(nxt.get("crashed")[done].double().mean()),
        f"{prefix}episode_cost": float(nxt.get("episode_cost")[done].sum(-1).double().mean()),
        f"{prefix}avg_step_reward": float((nxt.get("episode_reward")[done].squeeze(-1) / length).mean()),
        f"{prefix}episode_length": float(length.mean()),
        f"{prefix}return_eff": float(objectives[:, 0].mean()),
        f"{prefix}return_flow": float(objectives[:, 1].mean()),
        f"{prefix}return_comf": float(objectives[:, 2].mean()),
    })
    return out
