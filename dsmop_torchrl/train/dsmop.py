"""DSMOP-Drive as an agent (:class:`DSMOPAgent`): one ``update(batch)`` per collected batch, the paper's stages.

One update follows Sec. III-A / Fig. 1 of the paper:

* (A) policy evaluation (:meth:`DSMOPAgent.policy_evaluation`): the objective heads' rewards
  (:class:`~dsmop_torchrl.objectives.shaping.HeadRewards`), GAE targets ``R = A + V(s; phi_targ)`` from the lagged target critic, then
  ``K_v`` shuffled passes of ``L = L_V + lambda_JEPA L_JEPA`` over minibatches (Eq. 1-2, 15-18; one
  Adam over the shared encoder's deduplicated parameters, the JEPA target encoder's EMA after each
  minibatch step, the critic's lagged target after each pass);
* the advantages again with the refined online critic, and the :class:`~dsmop_torchrl.hooks.ConstraintCheck`;
* (B) one NCR-PG step (Eq. 3-9) if every constraint holds, else (C) a rectification step on the most
  violated one (Eq. 10) (:meth:`DSMOPAgent.policy_improvement`).

``dsmop_paper`` is the same agent in the paper's own configuration (``recipes/config/algo/dsmop_paper.yaml``).
The ablations: ``dsmop_no_jepa`` is the same agent with ``lambda_JEPA = 0`` (the JEPA loss is not
evaluated); ``dsmop_no_dsrmopo`` gives a :class:`~dsmop_torchrl.objectives.NaturalGradientUpdater`
instead of the NCR-PG updater, which then ascends the linear scalarization
``sum_i xi_i A_i - w A_cost`` of the standardized advantages (a plain natural-gradient step, no
constraint branch). :meth:`DSMOPAgent.from_config` builds any of the three from a recipe config
(``recipes/config/algo/dsmop.yaml`` and the shared groups); the agent itself reads no config.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.keys import next_key as _next
from dsmop_torchrl.objectives import JEPALoss, MultiHeadValueLoss, NaturalGradientUpdater, NCRPGUpdater
from dsmop_torchrl.objectives.finite import check_finite
from dsmop_torchrl.objectives.shaping import HeadRewards
from dsmop_torchrl.objectives.value import _get_entry, _loss_mask
from dsmop_torchrl.train.agent import (LeafSoftUpdate, loss_inputs, make_adam, optimizer_step, shuffled_index_passes,
                                       standardize)
from dsmop_torchrl.train.metrics import diagnostics_metrics, ncrpg_metrics, policy_entropy

ALGOS = ("dsmop", "dsmop_paper", "dsmop_no_jepa", "dsmop_no_dsrmopo")
#: the advantage column the ablation w/o DSR-MOPO writes and its natural-gradient step ascends
SCALARIZED_ADVANTAGE = "advantage_scalarized"

def episode_horizon(c: dict) -> int:
    """The most decisions an episode of the run's env can have: time_limit x policy_frequency."""
    from dsmop_torchrl.envs import ENV_ID_V1, MergeRampEnv, MergeRampV1Env, env_id_of_config

    cls = MergeRampV1Env if env_id_of_config(c) == ENV_ID_V1 else MergeRampEnv
    env_config = {**cls.default_config(), **c["env"]["config"]}
    return max(1, round(env_config["time_limit"] * env_config["policy_frequency"]))


class DSMOPAgent:
    """DSMOP-Drive (and its ablations): policy evaluation with DC-JEPA, the constraint check, DSR-MOPO.

    Args:
        actor: the ``ProbabilisticActor`` the updater steps (the batch holds its actions and log-probs).
        value_loss: :class:`~dsmop_torchrl.objectives.MultiHeadValueLoss` over ``H = K + k`` heads (K >= 1
            objectives, then the k >= 1 costs, ``k = check.num_constraints``; on the merge ramp eff, flow,
            comf, cost) with its GAE estimator made (``make_value_estimator``); its target parameters
            are the lagged critic. Its ``head_names`` name the logged metrics (``policy/lambda_<name>``).
        jepa_loss: :class:`~dsmop_torchrl.objectives.JEPALoss` sharing the value network's encoder;
            ``jepa_coeff = 0`` leaves it out (the ablation w/o DC-JEPA).
        updater: :class:`~dsmop_torchrl.objectives.NCRPGUpdater` (DSR-MOPO: NCR-PG or rectification),
            or :class:`~dsmop_torchrl.objectives.NaturalGradientUpdater` (the ablation w/o DSR-MOPO;
            its advantage key is set to :data:`SCALARIZED_ADVANTAGE`). An NCR-PG updater's
            ``objective_heads`` / ``cost_heads`` are checked against the H heads here, and it needs one
            cost head per constraint of ``check``.
        check: the :class:`~dsmop_torchrl.hooks.ConstraintCheck` that picks the branch (k constraints).
        head_rewards: :class:`~dsmop_torchrl.objectives.shaping.HeadRewards` (default ``raw``); the value
            loss is set to read its key.
        lr, k_v, minibatch, max_grad_norm: stage A's Adam, passes, minibatch size and gradient clipping.
        target_keep: the lagged critic's ``phi_targ <- target_keep phi_targ + (1 - target_keep) phi``, per pass.
        jepa_tau: Eq. 16's EMA of the target encoder, per minibatch step.
        xi, scalarized_cost_weight: the ablation w/o DSR-MOPO's scalarization ``sum_i xi_i A_i - w sum_j A_cost_j``
            over the first K and the last k heads; ``xi`` defaults to K ones.
        reuse_batches: how many batches the policy step learns from: this epoch's and up to
            ``reuse_batches - 1`` earlier ones (:meth:`policy_batch`; a deviation when > 1). 1 (default):
            the paper, this epoch's batch only. Stage A and the constraint check use this epoch's batch only.

    ``update(batch)`` returns ``critic/*`` (stage A), ``constraint/*`` (the check's report) and
    ``policy/*`` (the updater's diagnostics; ``policy/entropy``; for DSR-MOPO ``policy/ncr_share`` and
    ``policy/lambda_<head>``; with ``reuse_batches > 1`` ``policy/reused_batches`` and
    ``policy/reuse_weight``, the mean truncated ratio of the earlier batches' actions). ``state_dict()``
    holds the losses (with their target parameters), the optimizer, the updater, the check and the
    kept batches; the actor's weights are checkpointed apart.

    Example:
        >>> from dsmop_torchrl.train.dsmop import DSMOPAgent
        >>> agent = DSMOPAgent.from_config(config, actor, obs_shape, action_spec)  # doctest: +SKIP
        >>> metrics = agent.update(batch)  # doctest: +SKIP
    """

    def __init__(self, actor, value_loss: MultiHeadValueLoss, jepa_loss: JEPALoss,
                 updater: NCRPGUpdater | NaturalGradientUpdater, check: ConstraintCheck, *,
                 head_rewards: HeadRewards | None = None, lr: float = 1e-3, k_v: int = 10, minibatch: int = 256,
                 max_grad_norm: float = 1.0, target_keep: float = 0.8, jepa_tau: float = 0.99,
                 xi: Sequence[float] | None = None, scalarized_cost_weight: float = 1.0,
                 reuse_batches: int = 1) -> None:
        if isinstance(reuse_batches, bool) or not isinstance(reuse_batches, int) or reuse_batches < 1:
            raise ValueError(f"reuse_batches must be an integer >= 1, got {reuse_batches!r}")
        num_heads, num_costs = value_loss.num_heads, check.num_constraints
        self.num_objectives = num_heads - num_costs
        if self.num_objectives < 1:
            raise ValueError(f"DSMOPAgent needs K >= 1 objective heads before the check's {num_costs} cost head(s); "
                             f"the value loss has {num_heads} heads {value_loss.head_names}")
        if isinstance(updater, NCRPGUpdater):
            updater.check_heads(num_heads)
            if len(updater.cost_heads) != num_costs:
                raise ValueError(f"NCRPGUpdater(cost_heads={updater.cost_heads}) names {len(updater.cost_heads)} cost "
                                 f"heads, the check has {num_costs} constraints: one cost head per constraint")
            objective_heads = updater.objective_heads
        else:
            objective_heads = tuple(range(self.num_objectives))
        #: the objective heads' names, in the updater's order (policy/lambda_<name>)
        self.objective_names = tuple(value_loss.head_names[h] for h in objective_heads)
        xi = (1.0,) * self.num_objectives if xi is None else xi
        if len(xi) != self.num_objectives:
            raise ValueError(f"xi needs {self.num_objectives} weights (one per objective head "
                             f"{value_loss.head_names[:self.num_objectives]}), got {list(xi)}")
        self.actor, self.value_loss, self.jepa_loss, self.updater, self.check = actor, value_loss, jepa_loss, updater, check
        self.head_rewards = HeadRewards() if head_rewards is None else head_rewards
        if self.head_rewards.mode != "raw" and self.num_objectives != 3:
            raise ValueError(f"head_rewards={self.head_rewards.mode!r} normalizes the merge ramp's 3 objectives "
                             f"(eff, flow, comf); with {self.num_objectives} objectives use HeadRewards('raw')")
        if value_loss.tensor_keys.objectives != self.head_rewards.key:
            value_loss.set_keys(objectives=self.head_rewards.key)
        self.ncrpg = isinstance(updater, NCRPGUpdater)
        # the updater reads what the value loss writes: the heads' advantages (NCR-PG), or their
        # scalarization (w/o DSR-MOPO), built from them in policy_improvement
        updater.set_keys(advantage=value_loss.tensor_keys.advantage if self.ncrpg else SCALARIZED_ADVANTAGE)
        # the encoder is shared by both losses: one optimizer over the deduplicated parameters (Eq. 18)
        self.params = list(dict.fromkeys([*value_loss.parameters(), *jepa_loss.parameters()]))
        self.optimizer = make_adam(self.params, lr)
        self.value_target = LeafSoftUpdate(value_loss, eps=target_keep)
        self.jepa_target = LeafSoftUpdate(jepa_loss, eps=jepa_tau)
        self.k_v, self.minibatch, self.max_grad_norm = int(k_v), int(minibatch), max_grad_norm
        self.xi, self.scalarized_cost_weight = tuple(float(x) for x in xi), float(scalarized_cost_weight)
        self.reuse_batches = reuse_batches
        # the last reuse_batches - 1 batches, oldest first
        self.kept: list[TensorDictBase] = []
        self.keep_count = reuse_batches - 1

    @classmethod
    def from_config(cls, c: Mapping, actor, obs_shape, action_spec, horizon: int | None = None) -> "DSMOPAgent":
        """The agent of a ``merge_dsmop`` config (``algo``, ``model``, ``critic``, ``jepa``, ``updater``,
        ``reward``, ``constraint``) around ``actor``; ``horizon`` defaults to :func:`episode_horizon`.

        The networks are built in a fixed order after the actor (value network, action encoder,
        predictor), so a seed gives the same initial weights as every earlier version of the recipe.
        """
        from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, make_value_module

        if c["algo"] not in ALGOS:
            raise ValueError(f"unknown algo {c['algo']!r}: one of {list(ALGOS)}")
        m, cr, u, r, k = c["model"], c["critic"], c["updater"], c["reward"], c["constraint"]
        jepa_coef = 0.0 if c["algo"] == "dsmop_no_jepa" else c["jepa"]["coef"]
        # with DC-JEPA the value network also writes its latent, which JEPALoss then reads (one encoder pass less)
        value_module = make_value_module(tuple(obs_shape), num_heads=4, latent_dim=m["latent_dim"],
                                         encoder_hidden=tuple(m["critic_hidden"]), head_hidden=tuple(m["head_hidden"]),
                                         latent_key=JEPALoss.default_keys.latent if jepa_coef > 0 else None)
        value_loss = MultiHeadValueLoss(value_module, reward_scale=cr["reward_scale"])
        heads = HeadRewards(cr["head_rewards"], v_max=r["v_max"], flow_scale=r["flow_scale"], w_steer=r["w_steer"],
                            horizon=episode_horizon(c) if horizon is None else horizon, gamma=cr["gamma"])
        lmbda = cr["lmbda"]
        if cr.get("cost_lmbda") is not None:  # the objective heads keep lmbda, the cost head(s) get their own
            lmbda = [lmbda] * 3 + [cr["cost_lmbda"]] * (value_loss.num_heads - 3)
        value_loss.make_value_estimator(gamma=cr["gamma"], lmbda=lmbda)
        jepa_loss = JEPALoss(value_module, ActionEncoder(action_spec.shape[-1], m["action_embed"]),
                             LatentPredictor(m["latent_dim"], m["action_embed"], hidden=tuple(m["predictor_hidden"])),
                             jepa_coeff=jepa_coef)
        common = dict(max_kl=u["max_kl"], cg_iters=u["cg_iters"], cg_damping=u["cg_damping"],
                      line_search_steps=u["line_search_steps"])
        if c["algo"] == "dsmop_no_dsrmopo":
            updater = NaturalGradientUpdater(actor, **common)
        else:
            updater = NCRPGUpdater(actor, xi=r["xi"], psi1=u["psi1"], psi2=u["psi2"], **common)
        check = ConstraintCheck.from_config(k)
        return cls(actor, value_loss, jepa_loss, updater, check, head_rewards=heads, lr=cr["lr"], k_v=cr["k_v"],
                   minibatch=cr["minibatch"], max_grad_norm=cr["max_grad_norm"], target_keep=cr["target_keep"],
                   jepa_tau=c["jepa"]["tau"], xi=r["xi"], scalarized_cost_weight=u["scalarized_cost_weight"],
                   reuse_batches=u["reuse_batches"])

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """Stages A, then the check and B or C, on a batch ``[*B, T]`` the current actor collected."""
        metrics = self.policy_evaluation(batch)
        metrics.update(self.policy_improvement(batch))
        return metrics

    def policy_evaluation(self, batch: TensorDictBase) -> dict[str, float]:
        """Stage A: K_v passes of L = L_V + lambda_JEPA L_JEPA over minibatches (Eq. 2, 17, 18)."""
        value_loss, jepa_loss = self.value_loss, self.jepa_loss
        self.head_rewards(batch)
        value_loss.compute_advantage(batch)  # targets R = A + V(s; phi_targ), the lagged critic
        flat = batch.reshape(-1)
        use_jepa = self.uses_jepa
        sums = {"loss_value": 0.0, "loss_jepa": 0.0}
        steps = 0
        inputs = loss_inputs(flat, [*value_loss.in_keys, *(jepa_loss.in_keys if use_jepa else ())],
                             [value_loss, jepa_loss] if use_jepa else [value_loss])
        # the minibatch loop runs on tensors (rows of the flat batch's entries): the losses' own
        # equations (head_losses, prediction_error), without a TensorDict per minibatch
        vk, jk = value_loss.tensor_keys, jepa_loss.tensor_keys
        value_loss._check_value_key()
        observations = [_get_entry(value_loss, inputs, key) for key in value_loss.value_network.in_keys]
        target = _get_entry(value_loss, inputs, vk.value_target, " (call compute_advantage(td) first)")
        mask = _loss_mask(value_loss, inputs, inputs.batch_size)
        value_network = value_loss.network_call()
        if use_jepa:
            target_encoder = jepa_loss.target_encoder()
            jepa_rows = [_get_entry(jepa_loss, inputs, key)
                         for key in (jk.observation, _next(jk.observation), jk.action, _next(jk.terminated))]
            padding = _loss_mask(jepa_loss, inputs, inputs.batch_size)
        # the losses' input guard, once per update for the whole batch (the loop below does not call
        # their forward, which holds it)
        check_finite(value_loss, {**dict(zip(value_loss.value_network.in_keys, observations)),
                                  vk.value_target: target})  # the observations first: a nan there reaches the target
        if use_jepa:
            check_finite(jepa_loss, dict(zip((jk.observation, _next(jk.observation), jk.action), jepa_rows[:3])))
        for one_pass in shuffled_index_passes(inputs.numel(), self.minibatch, self.k_v, equal=False):
            for idx in one_pass:
                out = value_network(*(o[idx] for o in observations))
                value = _get_entry(value_loss, out, vk.state_value)
                per_head = value_loss.head_losses(value, target[idx], None if mask is None else mask[idx])[0]
                loss_value = per_head.sum()
                loss = loss_value
                if use_jepa:
                    next_observation, action, terminated = (x[idx] for x in jepa_rows[1:])
                    # the value network's z_t (Eq. 1 = Eq. 15's phi): encoded once, where it writes it
                    latent = out.get(jk.latent)
                    if latent is None:
                        latent = jepa_loss.online_latent(jepa_rows[0][idx])
                    loss_jepa = jepa_loss.jepa_coeff * jepa_loss.prediction_error(
                        latent, next_observation, action, terminated, None if padding is None else padding[idx],
                        target_encoder=target_encoder)
                    loss = loss + loss_jepa
                    sums["loss_jepa"] += loss_jepa.item()
                optimizer_step(self.optimizer, loss, self.params, self.max_grad_norm)
                if use_jepa:
                    self.jepa_target.step()  # Eq. 16
                sums["loss_value"] += loss_value.item()
                steps += 1
            self.value_target.step()  # the lagged target follows the online critic
        with torch.no_grad():
            diag = value_loss(flat)
        out = {f"critic/{k}": v / steps for k, v in sums.items()}
        out.update({f"critic/{k}": float(v) for k, v in diag.items() if k.startswith("explained_variance")})
        return out

    def policy_improvement(self, batch: TensorDictBase, rectify: int | None | str = "check") -> dict[str, float]:
        """Advantages from the refined critic, ConstraintCheck, then NCR-PG or rectification (Eq. 3-10).

        Logs ``constraint/*`` (the report), ``policy/*`` (the updater's diagnostics) and, per epoch,
        ``policy/entropy`` (the policy's mean entropy on the batch, before the step) and for DSR-MOPO
        ``policy/ncr_share`` and ``policy/lambda_<head>`` (``ncrpg_metrics``).

        ``rectify``: ``"check"`` (training) takes the branch the check picks; a study may force one
        instead (``None``: NCR-PG; an index: the rectification of that cost head), the check still
        running and reporting (``recipes/studies/step_effect.py``). DSR-MOPO only.
        """
        self.value_loss.compute_advantage(batch, use_target=False)
        report = self.check(batch)
        metrics = report.to_dict()
        if rectify != "check" and not self.ncrpg:
            raise ValueError("only DSR-MOPO (NCRPGUpdater) has branches to force; this agent takes one plain step")
        step_batch = batch
        if self.reuse_batches > 1:
            step_batch, reuse = self.policy_batch(batch)
            metrics.update(reuse)
        if self.keep_count > 0:
            self.keep(batch)
        batch = step_batch
        if not self.ncrpg:
            adv = standardize(batch[self.value_loss.tensor_keys.advantage], correction=1, eps=1e-8)
            xi = torch.tensor(self.xi, dtype=adv.dtype)
            objectives, costs = adv[..., :self.num_objectives], adv[..., self.num_objectives:]
            batch[SCALARIZED_ADVANTAGE] = (objectives * xi).sum(-1) - self.scalarized_cost_weight * costs.sum(-1)
            metrics["policy/entropy"] = policy_entropy(self.actor, batch)
            diag = self.updater.update(batch)
            metrics.update(diagnostics_metrics(diag, "policy/"))
        else:
            diag = self.updater.update(batch, rectify=report.most_violated if rectify == "check" else rectify)
            metrics.update(diagnostics_metrics(diag, "policy/"))  # policy/entropy: the updater's, before the step
            metrics.update(ncrpg_metrics(diag, self.check.history, names=self.objective_names))
        return metrics

    @property
    def uses_jepa(self) -> bool:
        """Whether stage A trains DC-JEPA (lambda_JEPA > 0; 0 is the ablation w/o DC-JEPA)."""
        return float(self.jepa_loss.jepa_coeff) > 0

    def kept_keys(self) -> list:
        """What :meth:`keep` keeps of a batch: the value loss's inputs (observations, the heads' rewards,
        the cost, done flags), the actor's inputs, the action and its behaviour log-probability."""
        keys = self.updater.tensor_keys
        value_keys = [k for k in self.value_loss.in_keys if k != self.value_loss.tensor_keys.value_target]
        return list(dict.fromkeys([*value_keys, *self.actor.in_keys, keys.action, keys.sample_log_prob]))

    def keep(self, batch: TensorDictBase) -> None:
        """Keeps this epoch's batch (:meth:`kept_keys`, as collected) for the next ``reuse_batches - 1`` updates."""
        self.kept = [*self.kept, batch.select(*self.kept_keys()).detach().clone()][-self.keep_count:]

    def last_kept(self, count: int) -> list[TensorDictBase]:
        """The last ``count`` kept batches, oldest first (none for ``count = 0``)."""
        return self.kept[max(0, len(self.kept) - count):]

    def behaviour_log_ratio(self, old: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``log pi(a|s)`` of a kept batch's actions under the current actor, and ``log pi - log mu``."""
        keys = self.updater.tensor_keys
        log_prob = self.actor.get_dist(old.select(*self.actor.in_keys).copy()).log_prob(old[keys.action])
        return log_prob, log_prob - old[keys.sample_log_prob].reshape(log_prob.shape)

    @torch.no_grad()
    def policy_batch(self, batch: TensorDictBase) -> tuple[TensorDictBase, dict[str, float]]:
        """The policy step's batch: this epoch's (its advantages as they are) and the kept earlier ones, flat.

        A kept batch was collected by an earlier policy ``mu``. Its advantages come from the current
        critic with :func:`~dsmop_torchrl.objectives.estimators.truncated_trace_gae` (each trace cut by the
        next action's ``min(1, pi / mu)``), each weighted by its own action's ``min(1, pi / mu)``
        (V-trace's policy-gradient weight), and its behaviour log-probability is replaced by the
        current policy's. So every row's ratio is 1 at the step's start, the surrogate's gradient there
        is V-trace's, ``E_mu[min(1, rho) grad log pi A]``, and the trust region and line search bound
        the KL from the current policy on every kept state (as GePPO does, Queeney et al., 2021).
        """
        keys = self.updater.tensor_keys
        # the heads' advantages: the ablation w/o DSR-MOPO scalarizes them after this, over all the rows
        advantage = self.value_loss.tensor_keys.advantage
        step_keys = list(dict.fromkeys([*self.actor.in_keys, keys.action, keys.sample_log_prob, advantage]))
        parts, weights = [batch.select(*step_keys).reshape(-1)], []
        for old in self.last_kept(self.reuse_batches - 1):
            old = old.clone(False)  # new entries stay off the kept batch
            log_prob, log_ratio = self.behaviour_log_ratio(old)
            self.value_loss.compute_advantage(old, use_target=False, log_ratio=log_ratio)
            weight = log_ratio.clamp(max=0.0).exp()
            old.set(advantage, old[advantage] * weight[..., None])
            old.set(keys.sample_log_prob, log_prob.reshape(old[keys.sample_log_prob].shape))
            parts.append(old.select(*step_keys).reshape(-1))
            weights.append(weight.reshape(-1))
        metrics = {"policy/reused_batches": float(len(weights))}
        if weights:
            metrics["policy/reuse_weight"] = float(torch.cat(weights).mean())
        return torch.cat(parts), metrics

    def state_dict(self) -> dict:
        state = {"value_loss": self.value_loss.state_dict(), "jepa_loss": self.jepa_loss.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "updater": self.updater.state_dict(),
                 "check": self.check.state_dict()}
        if self.keep_count > 0:  # absent otherwise: the state of every run before reuse_batches existed
            state["kept"] = [{"batch_size": list(b.batch_size), "data": b.to_dict()} for b in self.kept]
        return state

    def load_state_dict(self, state: Mapping) -> None:
        self.value_loss.load_state_dict(state["value_loss"])
        self.jepa_loss.load_state_dict(state["jepa_loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updater.load_state_dict(state["updater"])
        self.check.load_state_dict(state["check"])
        self.kept = [TensorDict.from_dict(b["data"], batch_size=b["batch_size"]) for b in state.get("kept", [])]
