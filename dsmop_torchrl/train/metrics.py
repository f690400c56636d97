"""Episode statistics of a collected batch (the training-time counterparts of Table I's metrics)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase


def episode_metrics(batch: TensorDictBase, prefix: str = "train/", crash_penalty: float = 0.0) -> dict[str, float]:
    """Means over the episodes that finished in ``batch`` (read at their last step).

    ``avg_step_reward`` is each episode's mean per-step utility (episode_reward / length), averaged
    over episodes; ``crash_ratio`` the fraction of finished episodes that ended in an ego crash;
    ``episode_cost`` the mean episodic C_total.  With no finished episode the episode metrics are
    NaN (so a plot shows a gap instead of a fake zero) and ``n_episodes`` is 0; ``step_cost`` and
    ``step_reward`` (per-step means over the whole batch) are always defined.

    ``crash_penalty``: the env's ``MultiObjectiveReward.crash_penalty``, subtracted from ``reward`` on
    the ego's crash step (which ends the episode). It is added back, so ``step_reward`` and
    ``avg_step_reward`` stay the [0, 1] utility whatever the run trained on; with a penalty > 0,
    ``avg_step_reward_penalized`` reports the penalised signal the agent optimised.
    """
    nxt = batch.get("next")
    done = nxt.get("done").squeeze(-1)
    reward, episode_reward = nxt.get("reward"), nxt.get("episode_reward")
    if crash_penalty:
        penalty = crash_penalty * nxt.get("crashed").reshape(reward.shape).to(reward.dtype)
        reward, penalized_reward = reward + penalty, episode_reward
        episode_reward = episode_reward + penalty  # the crash step is the episode's last
    out = {
        f"{prefix}n_episodes": float(done.sum()),
        f"{prefix}step_cost": float(nxt.get("cost").sum(-1).mean()),
        f"{prefix}step_reward": float(reward.mean()),
    }
    names = ("success_rate", "crash_ratio", "episode_cost", "avg_step_reward", "episode_length",
             "return_eff", "return_flow", "return_comf") + (("avg_step_reward_penalized",) if crash_penalty else ())
    if not bool(done.any()):
        out.update({f"{prefix}{n}": float("nan") for n in names})
        return out
    length = nxt.get("step_count")[done].squeeze(-1).to(torch.float64)
    objectives = nxt.get("episode_objectives")[done].to(torch.float64)
    out.update({
        f"{prefix}success_rate": float(nxt.get("is_success")[done].double().mean()),
        f"{prefix}crash_ratio": float(nxt.get("crashed")[done].double().mean()),
        f"{prefix}episode_cost": float(nxt.get("episode_cost")[done].sum(-1).double().mean()),
        f"{prefix}avg_step_reward": float((episode_reward[done].squeeze(-1) / length).mean()),
        f"{prefix}episode_length": float(length.mean()),
        f"{prefix}return_eff": float(objectives[:, 0].mean()),
        f"{prefix}return_flow": float(objectives[:, 1].mean()),
        f"{prefix}return_comf": float(objectives[:, 2].mean()),
    })
    if crash_penalty:
        out[f"{prefix}avg_step_reward_penalized"] = float((penalized_reward[done].squeeze(-1) / length).mean())
    return out


def diagnostics_metrics(diagnostics, prefix: str = "policy/") -> dict[str, float]:
    """An updater's diagnostics TensorDict as flat scalars.

    Scalars become ``prefix + key``, vectors ``key_i`` and matrices ``key_i_j`` (row, column), so
    NCR-PG's ``grad_cosine_cost_0_1`` reads "cost 0 against objective 1" rather than a flat index.
    """
    out: dict[str, float] = {}
    for key, value in diagnostics.items():
        if value.numel() == 1:
            out[f"{prefix}{key}"] = float(value.reshape(()))
        elif value.dim() == 2:
            out.update({f"{prefix}{key}_{i}_{j}": float(v)
                        for i, row in enumerate(value) for j, v in enumerate(row)})
        else:
            out.update({f"{prefix}{key}_{i}": float(v) for i, v in enumerate(value.reshape(-1))})
    return out


#: NCR-PG's objective heads, in advantage-column order (Eq. 11-13)
OBJECTIVE_HEADS = ("eff", "flow", "comf")


def ncrpg_metrics(diagnostics, reports, prefix: str = "policy/", names=OBJECTIVE_HEADS) -> dict[str, float]:
    """What DSR-MOPO's policy step did this epoch, for plots over a run.

    - ``ncr_share``: the share of NCR-PG (Eq. 6-9) among the branch decisions of ``reports`` (the
      ConstraintCheck's history, the last 100 epochs by default, this one included): a check that
      finds no violated constraint sends the epoch to NCR-PG, otherwise to a rectification (Eq. 10).
      It counts decisions, whether or not the line search then accepted the step.
    - ``lambda_<name>``: lambda*_i of Eq. 8 per objective head on NCR-PG epochs, NaN where no lambda*
      was solved (rectification epochs, and an NCR-PG step skipped before the QP; the ``lambda_<i>``
      keys log 0 there), so a plot's mean is over the solved epochs only.

    The policy entropy of the batch is the updater's ``entropy`` diagnostic (``policy/entropy``).
    """
    reports = list(reports)
    out: dict[str, float] = {}
    if reports:
        out[f"{prefix}ncr_share"] = sum(r.most_violated is None for r in reports) / len(reports)
    lam = diagnostics["lambda"].reshape(-1)
    solved = int(diagnostics["branch"]) == 0 and float(lam.sum()) > 0  # lambda* lies on the simplex
    for name, value in zip(names, lam):
        out[f"{prefix}lambda_{name}"] = float(value) if solved else float("nan")
    return out


def policy_entropy(actor, batch: TensorDictBase) -> float:
    """Mean entropy (nats) of ``actor``'s action distribution over the batch's states (no grad; the
    batch is not written to). NaN when the distribution has no ``entropy()``."""
    with torch.no_grad():
        dist = actor.get_dist(batch.select(*actor.in_keys).reshape(-1).copy())
        try:
            entropy = dist.entropy()
        except NotImplementedError:
            return float("nan")
    return float(entropy.reshape(batch.numel(), -1).sum(-1).mean())
