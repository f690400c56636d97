"""The policy step on earlier batches too (``updater.reuse_batches``): truncated-trace GAE and the kept batches.

References: TorchRL's GAE (the on-policy case), the explicit sum over each step's trace products
(the off-policy case), and the value network and actor evaluated here by hand on the kept batches.
"""
import copy

import pytest
import torch
from torchrl.objectives.value.functional import generalized_advantage_estimate

from dsmop_torchrl.checkpoint import save_checkpoint
from dsmop_torchrl.objectives import MultiHeadValueLoss
from dsmop_torchrl.objectives.estimators import truncated_trace_gae
from dsmop_torchrl.train import dsmop as dsmop_module
from test_agent import build_agent, fixed_batch, same, small_config

GAMMA, LMBDA = 0.9, torch.tensor([0.95, 0.95, 0.95, 0.2])


def random_rollout(B=3, T=12, H=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    value, next_value, reward = (torch.randn(B, T, H, generator=g, dtype=torch.float64) for _ in range(3))
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    done[0, 4] = done[1, 7] = done[2, 2] = done[2, 9] = True
    terminated = done.clone()
    terminated[2, 9] = False  # a truncation inside the row: bootstrap, but no trace across
    log_ratio = torch.randn(B, T, generator=g, dtype=torch.float64) * 0.7  # ratios both sides of 1
    return value, next_value, reward, done, terminated, log_ratio


def explicit_sum(gamma, lmbda, value, next_value, reward, done, terminated, log_ratio):
    """A_s = sum_{t >= s} (gamma lambda)^(t - s) prod_{i = s+1}^{t} [min(1, rho_i) (1 - done_{i-1})] delta_t."""
    B, T, H = value.shape
    delta = reward + gamma * (~terminated).double() * next_value - value
    rho = log_ratio.exp()
    out = torch.zeros_like(value)
    for b in range(B):
        for h in range(H):
            for s in range(T):
                total, product = 0.0, 1.0
                for t in range(s, T):
                    if t > s:
                        product *= gamma * float(lmbda[h]) * min(1.0, float(rho[b, t])) * (1.0 - float(done[b, t - 1, 0]))
                    total += product * float(delta[b, t, h])
                out[b, s, h] = total
    return out


def test_on_policy_batch_gives_torchrl_gae():
    value, next_value, reward, done, terminated, _ = random_rollout()
    ours = truncated_trace_gae(GAMMA, LMBDA, value, next_value, reward, done, terminated, torch.zeros(3, 12))
    theirs, _ = generalized_advantage_estimate(GAMMA, LMBDA.double().expand(reward.shape), value, next_value, reward,
                                               done.expand(reward.shape), terminated.expand(reward.shape), time_dim=-2)
    # TorchRL multiplies gamma by its float32 flags: agreement to float32's rounding of gamma
    torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=1e-6)


def test_off_policy_batch_matches_the_explicit_sum_of_cut_traces():
    rollout = random_rollout(seed=3)
    ours = truncated_trace_gae(GAMMA, LMBDA, *rollout)
    torch.testing.assert_close(ours, explicit_sum(GAMMA, LMBDA, *rollout), rtol=1e-10, atol=1e-10)
    # a larger ratio than 1 never lengthens a trace: ratios clipped at 1 give the same advantages
    value, next_value, reward, done, terminated, log_ratio = rollout
    assert torch.equal(ours, truncated_trace_gae(GAMMA, LMBDA, value, next_value, reward, done, terminated,
                                                 log_ratio.clamp(max=0.0)))
    # and the trace of a row's first action is never read (its weight is the caller's)
    first = log_ratio.clone()
    first[:, 0] = -5.0
    assert torch.equal(ours, truncated_trace_gae(GAMMA, LMBDA, value, next_value, reward, done, terminated, first))


@pytest.mark.parametrize("bad, message", [
    ({"log_ratio": torch.zeros(3, 11)}, "log_ratio has shape"),
    ({"done": torch.zeros(3, 12, 2, dtype=torch.bool)}, "done has shape"),
    ({"lmbda": torch.ones(3)}, "lmbda must be one number or one per head"),
    ({"time_dim": -1}, "time_dim is the heads' dimension"),
])
def test_bad_inputs_are_named(bad, message):
    value, next_value, reward, done, terminated, log_ratio = random_rollout()
    args = dict(gamma=GAMMA, lmbda=LMBDA, value=value, next_value=next_value, reward=reward, done=done,
                terminated=terminated, log_ratio=log_ratio)
    time_dim = bad.pop("time_dim", -2)
    args.update(bad)
    with pytest.raises(ValueError, match=message):
        truncated_trace_gae(*args.values(), time_dim=time_dim)


def reuse_config(reuse: int) -> dict:
    return small_config("dsmop", **{"constraint.cost_limit": 10.0, "updater.reuse_batches": reuse})


def test_zero_log_ratio_gives_the_value_loss_its_on_policy_gae():
    c = small_config("dsmop")
    c["critic"]["cost_lmbda"] = 0.2  # per-head lambda reaches both paths
    actor, agent = build_agent(c)
    batch = fixed_batch(actor)
    agent.head_rewards(batch)
    on = agent.value_loss.compute_advantage(batch.clone(), use_target=False)
    off = agent.value_loss.compute_advantage(batch.clone(), use_target=False, log_ratio=torch.zeros(batch.shape))
    for key in ("advantage", "value_target"):
        torch.testing.assert_close(off[key], on[key], rtol=1e-5, atol=1e-5)


def test_policy_batch_reweights_the_kept_batches_from_the_current_critic_and_policy():
    actor, agent = build_agent(reuse_config(3))
    batches = [fixed_batch(actor, B=2 + e) for e in range(3)]  # three sizes: rows are told apart by count
    for e, batch in enumerate(batches[:2]):
        torch.manual_seed(e)
        agent.update(batch)
    current = batches[2]
    agent.head_rewards(current)
    agent.value_loss.compute_advantage(current, use_target=False)
    step, metrics = agent.policy_batch(current)
    assert metrics["policy/reused_batches"] == 2.0
    assert step.shape == (sum(b.numel() for b in batches),)
    n_now = current.numel()
    # this epoch's rows as they are
    for key in ("observation", "action", "action_log_prob", "advantage"):
        assert torch.equal(step[:n_now][key], current.reshape(-1)[key]), key
    # the kept rows, oldest first: recomputed here from the current actor and critic
    lmbda = torch.tensor([0.95] * 4)  # small_config: one lambda
    start, weights = n_now, []
    for old in batches[:2]:
        rows = step[start:start + old.numel()]
        start += old.numel()
        with torch.no_grad():
            log_pi = actor.get_dist(old.select("observation").copy()).log_prob(old["action"])
            loss = agent.value_loss
            with loss.value_network_params.to_module(loss.value_network):
                value = loss.value_network(old.select("observation").copy())["state_value"]
                next_value = loss.value_network(old["next"].select("observation").copy())["state_value"]
        log_ratio = log_pi - old["action_log_prob"]
        advantage = explicit_sum(0.99, lmbda, value.double(), next_value.double(), loss.head_reward(old).double(),
                                 old["next", "done"], old["next", "terminated"], log_ratio.double())
        weight = log_ratio.clamp(max=0).exp()
        torch.testing.assert_close(rows["advantage"], (advantage * weight[..., None].double()).float().reshape(-1, 4),
                                   rtol=1e-4, atol=1e-5)
        # the surrogate's ratio is 1 where the step starts
        torch.testing.assert_close(rows["action_log_prob"], log_pi.reshape(-1))
        assert torch.equal(rows["observation"], old["observation"].reshape(-1, 5, 5))
        weights.append(weight.reshape(-1))
    assert bool((torch.cat(weights) < 1).any())  # the policy moved: some actions are down-weighted
    assert metrics["policy/reuse_weight"] == pytest.approx(float(torch.cat(weights).mean()), rel=1e-6)


def test_only_the_last_batches_are_kept_and_the_first_epoch_is_the_paper_step():
    one, three = reuse_config(1), reuse_config(3)
    actor1, agent1 = build_agent(one)
    actor3, agent3 = build_agent(three)
    seen = []
    for e in range(4):
        b1, b3 = fixed_batch(actor1), fixed_batch(actor3)
        seen.append(b3["observation"])
        torch.manual_seed(e)
        m1 = agent1.update(b1)
        torch.manual_seed(e)
        m3 = agent3.update(b3)
        if e == 0:  # nothing kept yet: the same step
            assert m3.pop("policy/reused_batches") == 0.0
            assert all(same(m1[k], m3[k], exact=True) for k in m1) and m1.keys() == m3.keys()
        else:
            assert m3["policy/reused_batches"] == min(e, 2)
    assert not agent1.kept and "kept" not in agent1.state_dict()
    assert [torch.equal(k["observation"], s) for k, s in zip(agent3.kept, seen[2:])] == [True, True]
    assert not all(torch.equal(p, q) for p, q in zip(actor1.parameters(), actor3.parameters()))


def test_kept_batches_travel_in_a_weights_only_checkpoint_and_the_next_update_is_the_same(tmp_path):
    c = reuse_config(3)
    actor, agent = build_agent(c)
    for e in range(2):
        torch.manual_seed(e)
        agent.update(fixed_batch(actor))
    save_checkpoint(tmp_path / "ckpt.pt", {"actor": actor.state_dict(), "agent": agent.state_dict()})
    saved = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    actor2, agent2 = build_agent(c)
    actor2.load_state_dict(copy.deepcopy(saved["actor"]))
    agent2.load_state_dict(copy.deepcopy(saved["agent"]))
    assert len(agent2.kept) == 2
    torch.manual_seed(5)
    a = agent.update(fixed_batch(actor))
    torch.manual_seed(5)
    b = agent2.update(fixed_batch(actor2))
    assert a["policy/reused_batches"] == 2.0 and all(same(a[k], b[k], exact=True) for k in a)
    assert all(torch.equal(p, q) for p, q in zip(actor.parameters(), actor2.parameters()))


def test_the_ablation_without_dsr_mopo_scalarizes_the_kept_rows_too():
    """w/o DSR-MOPO: the natural-gradient step's scalarized advantage is built after the kept rows join,
    from their reweighted per-head advantages, standardised over all the rows."""
    c = small_config("dsmop_no_dsrmopo", **{"updater.reuse_batches": 2})
    actor, agent = build_agent(c)
    torch.manual_seed(0)
    agent.update(fixed_batch(actor))
    batch = fixed_batch(actor, B=5)
    seen, update = {}, agent.updater.update

    def recording_update(step_batch, **kwargs):  # what the natural-gradient step is given
        seen["batch"] = step_batch.clone()
        return update(step_batch, **kwargs)

    agent.updater.update = recording_update
    torch.manual_seed(1)
    metrics = agent.update(batch)
    step = seen["batch"]
    assert metrics["policy/reused_batches"] == 1.0 and step.shape == (9 * 30,)  # 5 rows now + 4 kept, T = 30
    adv = step["advantage"]
    adv = (adv - adv.mean(0)) / (adv.std(0) + 1e-8)
    torch.testing.assert_close(step["advantage_scalarized"], adv[:, :3].sum(-1) - adv[:, 3])  # xi = 1, w = 1


def test_reuse_batches_must_be_a_count():
    with pytest.raises(ValueError, match="reuse_batches must be an integer >= 1, got 0"):
        build_agent(reuse_config(0))


class RenamedAdvantageValueLoss(MultiHeadValueLoss):
    """The value loss with its advantage written under another key (a user's ``set_keys``)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.set_keys(advantage="heads_advantage")


@pytest.mark.parametrize("algo", ["dsmop", "dsmop_no_dsrmopo"])
def test_the_policy_step_reads_the_advantage_where_the_value_loss_writes_it(algo, monkeypatch):
    """Renaming the value loss's advantage key changes no metric and no weight, and the policy step's
    batch then holds the heads' advantages under that key only (NCR-PG reads it; w/o DSR-MOPO
    scalarizes it), on this epoch's rows and the kept ones."""
    c = small_config(algo, **{"updater.reuse_batches": 2})

    def two_updates():
        actor, agent = build_agent(c)
        seen, update = {}, agent.updater.update

        def recording_update(step_batch, **kwargs):
            seen["keys"] = set(step_batch.keys())
            return update(step_batch, **kwargs)

        agent.updater.update = recording_update
        rows = []
        for epoch in range(2):
            torch.manual_seed(epoch)
            rows.append(agent.update(fixed_batch(actor)))
        return rows, [p.detach().clone() for p in actor.parameters()], seen["keys"]

    rows, weights, keys = two_updates()
    assert "advantage" in keys and "heads_advantage" not in keys
    monkeypatch.setattr(dsmop_module, "MultiHeadValueLoss", RenamedAdvantageValueLoss)
    renamed_rows, renamed_weights, renamed_keys = two_updates()
    assert "heads_advantage" in renamed_keys and "advantage" not in renamed_keys
    assert renamed_rows[1]["policy/reused_batches"] == 1.0
    assert all(same(renamed[k], row[k], exact=True) for row, renamed in zip(rows, renamed_rows) for k in row)
    for a, b in zip(weights, renamed_weights):
        assert torch.equal(a, b)


def test_stage_a_learns_from_this_epochs_batch_only():
    """updater.reuse_batches = 3: the policy step reads the kept batches, stage A (K_v passes of the
    critic with DC-JEPA) this epoch's rows alone, whatever the updater keeps."""
    actor, agent = build_agent(reuse_config(3))
    seen, head_losses = [], agent.value_loss.head_losses

    def counting_head_losses(value, target, mask=None):  # Eq. 2 of every minibatch and of the diagnostic pass
        seen.append(value.shape[:-1].numel())
        return head_losses(value, target, mask)

    agent.value_loss.head_losses = counting_head_losses
    sizes = [2, 3, 4]
    for e, B in enumerate(sizes):
        seen.clear()
        torch.manual_seed(e)
        metrics = agent.update(fixed_batch(actor, B=B))
        # K_v = 2 passes of minibatches, then one diagnostic pass, over this epoch's batch (T = 30)
        assert sum(seen[:-1]) == 2 * 30 * B and seen[-1] == 30 * B
        assert metrics["policy/reused_batches"] == min(e, 2)
    assert [k.shape[0] for k in agent.kept] == [3, 4]
