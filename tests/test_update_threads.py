"""The update's speed settings (issue 12): the training process's torch threads (``threads``) and the
critics' fused Adam (``train.agent.make_adam``)."""
import importlib.util

import pytest
import torch
from omegaconf import OmegaConf

from dsmop_torchrl.train.agent import make_adam
from dsmop_torchrl.train.checkpoint import check_resume_compatible
from dsmop_torchrl.train.spec.resolve import resolve_threads
from dsmop_torchrl.train.spec.schema import ConfigError
from recipe_helpers import ROOT, metrics, recipe_config


def _load_recipe(name):
    spec = importlib.util.spec_from_file_location(f"threads_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_auto_threads_is_torchs_count_and_a_count_is_kept(monkeypatch):
    monkeypatch.setattr(torch, "get_num_threads", lambda: 3)
    assert resolve_threads("auto") == 3 and resolve_threads(None) == 3
    assert resolve_threads(2) == 2


@pytest.mark.parametrize("bad", ["two", 0, -1, 1.5, True])
def test_bad_threads_names_the_key(bad):
    with pytest.raises(ConfigError, match="threads must be"):
        resolve_threads(bad)


def test_a_resume_may_change_the_threads():
    saved = {"threads": 1, "collector": {"workers": 2, "frames_per_epoch": 2048}}
    check_resume_compatible(saved, {**saved, "threads": 2})
    check_resume_compatible({"collector": saved["collector"]}, saved)  # a checkpoint from before the key


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_the_update_runs_with_the_threads_set_and_the_run_restores_them(tmp_path, monkeypatch, workers):
    """With 2 workers TorchRL's MultiSyncCollector lowers this process to max(1, threads - workers)
    threads when it starts them: the run sets its own count after that, for the update, and gives
    the process its count back when it ends."""
    module = _load_recipe("merge_dsmop")
    from dsmop_torchrl.train.dsmop import DSMOPAgent

    seen = []
    update = DSMOPAgent.update

    def recording_update(self, batch):
        seen.append(torch.get_num_threads())
        return update(self, batch)

    monkeypatch.setattr(DSMOPAgent, "update", recording_update)
    before = torch.get_num_threads()
    want = before + 1  # a count neither torch nor TorchRL would pick
    cfg = recipe_config("merge_dsmop", "dsmop", [
        "epochs=2", "collector.frames_per_epoch=256", f"collector.workers={workers}", f"threads={want}",
        "model.critic_hidden=[64]", "model.latent_dim=32", "critic.k_v=1", "eval.run=false", "logger.backend=none",
        "logger.video=false", "progress=false", f"output_dir={tmp_path}"])
    module.train(OmegaConf.create(cfg))
    assert seen == [want, want]
    assert [r["run/threads"] for r in metrics(tmp_path)] == [want, want]
    assert torch.get_num_threads() == before


def _regression_steps(optimizer_of, steps=25):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.ELU(), torch.nn.Linear(16, 2))
    x, y = torch.randn(64, 6), torch.randn(64, 2)
    opt = optimizer_of(list(net.parameters()))
    losses = []
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        loss = ((net(x) - y) ** 2).mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return net, opt, losses


def test_make_adam_is_fused_on_the_cpu_and_takes_adams_steps():
    net, opt, losses = _regression_steps(lambda p: make_adam(p, 1e-2))
    assert opt.param_groups[0]["fused"] is True
    ref, _, ref_losses = _regression_steps(lambda p: torch.optim.Adam(p, lr=1e-2, foreach=True))
    assert losses[-1] < 0.8 * losses[0]  # it learns
    for a, b in zip(net.parameters(), ref.parameters()):  # the same update up to float rounding
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert losses == pytest.approx(ref_losses, rel=1e-5)


def test_a_foreach_checkpoint_goes_on_with_foreach():
    """A checkpoint written before the fused default resumes on the path it was trained with."""
    _, old, _ = _regression_steps(lambda p: torch.optim.Adam(p, lr=1e-2, foreach=True), steps=2)
    fresh = make_adam([torch.nn.Parameter(p.detach().clone()) for group in old.param_groups
                       for p in group["params"]], 1e-2)
    fresh.load_state_dict(old.state_dict())
    assert fresh.param_groups[0]["foreach"] is True and not fresh.param_groups[0]["fused"]

