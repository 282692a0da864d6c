"""Iterative Agents Selection, the tri-stage schedule, REINFORCE, and the two interactions."""
import dataclasses
import math

import pytest
import torch

from a2si_core.config import AgentConfig, InteractionConfig, make_config
from a2si_core.model.agents import (IterativeAgentsSelection, TriStageSchedule,
                                    reinforce_loss)
from a2si_core.model.interaction import BaselineTransformer, ReliableAgentsInteraction

D, HEADS, FFN = 32, 4, 64


def _feats(seed=0, m=40, n=30):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(m, D, generator=g), torch.randn(n, D, generator=g)


def _ias(selection="tri_stage", **kw):
    torch.manual_seed(0)
    cfg = dataclasses.replace(AgentConfig(), selection=selection, **kw)
    return IterativeAgentsSelection(cfg, D, HEADS, FFN), cfg


def test_topk_picks_the_k_best_scores():
    ias, cfg = _ias("topk", num_agents=5, pool_size=20)
    with torch.no_grad():
        ias.score_head[1].weight.zero_()
        ias.score_head[1].bias.zero_()
        ias.score_bias.copy_(torch.randperm(20).float())
    img, pcd = _feats()
    for train in (True, False):
        ias.train(train)
        agents, bias, out = ias(img, pcd)
        expected = set(torch.argsort(ias.score_bias, descending=True)[:5].tolist())
        assert set(out.selected.tolist()) == expected
        assert agents.shape == (5, D) and bias.shape == (5,)
        assert torch.all(bias == 0)                       # straight-through: value 0
        assert out.actions.sum() == 5


def test_topk_bias_passes_task_gradient_to_scores():
    ias, _ = _ias("topk", num_agents=4, pool_size=12)
    img, pcd = _feats()
    _, bias, out = ias(img, pcd)
    (bias * torch.arange(4.0)).sum().backward()
    assert ias.score_bias.grad is not None and ias.score_bias.grad.abs().sum() > 0


def test_fixed_mode_has_no_pool():
    ias, cfg = _ias("fixed")
    agents, bias, out = ias(*_feats())
    assert ias.pool_size == cfg.num_agents == agents.shape[0]
    assert out.stage == 0 and torch.all(out.weights == 1)


def test_stage2_samples_in_training_and_is_deterministic_at_inference():
    ias, cfg = _ias("tri_stage", num_agents=6, pool_size=24)
    ias.set_stage(2)
    img, pcd = _feats()
    ias.train()
    draws = [ias(img, pcd)[2] for _ in range(4)]
    assert all(d.stage == 2 for d in draws)
    assert any(not torch.equal(draws[0].actions, d.actions) for d in draws[1:])
    for d in draws:     # soft mask beta + (1 - beta) a
        expected = cfg.soft_mask_beta + (1 - cfg.soft_mask_beta) * d.actions
        assert torch.allclose(d.weights, expected)

    ias.eval()          # Stage III regardless of the stage set for training
    runs = [ias(img, pcd) for _ in range(3)]
    for agents, _, out in runs:
        assert out.stage == 3
        assert torch.equal(out.selected, runs[0][2].selected)
        assert torch.equal(agents, runs[0][0])
    top = torch.topk(runs[0][2].scores, cfg.num_agents).indices
    assert set(runs[0][2].selected.tolist()) == set(top.tolist())


def test_reinforce_step_raises_probability_of_above_mean_query():
    ias, cfg = _ias("tri_stage", num_agents=6, pool_size=24)
    ias.set_stage(2)
    ias.train()
    img, pcd = _feats(3)
    torch.manual_seed(5)
    _, _, out = ias(img, pcd)
    task_loss = torch.tensor(0.8)
    alpha = 0.5
    loss = reinforce_loss(out, task_loss, alpha, cfg)
    rewards = alpha * out.local_rewards + (1 - alpha) * out.actions / task_loss
    adv = rewards - rewards.mean()
    q = int(torch.argmax(torch.where(out.actions > 0, adv, torch.full_like(adv, -1e9))))
    assert out.actions[q] == 1 and adv[q] > 0
    p_before = out.probs[q].item()
    opt = torch.optim.SGD(ias.parameters(), lr=0.05)
    opt.zero_grad()
    loss.backward()
    opt.step()
    # only the evaluation block moved: the policy loss must not reach the query pool
    assert ias.queries.grad is None or ias.queries.grad.abs().sum() == 0
    with torch.no_grad():
        _, _, after = ias(img, pcd)
    assert after.probs[q].item() > p_before


def test_reinforce_loss_is_zero_outside_stage2():
    ias, cfg = _ias("tri_stage")
    _, _, out = ias(*_feats())          # stage 1
    assert reinforce_loss(out, torch.tensor(1.0), 0.3, cfg).item() == 0.0


def test_reinforce_loss_formula():
    ias, cfg = _ias("tri_stage", pool_size=16, num_agents=4)
    ias.set_stage(2)
    _, _, out = ias(*_feats())
    alpha, task = 0.3, torch.tensor(2.0)
    r = alpha * out.local_rewards + (1 - alpha) * out.actions / 2.0
    expected = -((r - r.mean()) * out.log_probs).sum() - cfg.entropy_weight * out.entropies.sum()
    assert torch.allclose(reinforce_loss(out, task, alpha, cfg), expected)
    p = out.probs
    assert torch.allclose(out.entropies, -(p * p.log() + (1 - p) * (1 - p).log()), atol=1e-5)
    a = out.actions
    assert torch.allclose(out.log_probs, a * p.log() + (1 - a) * (1 - p).log(), atol=1e-5)


def test_schedule_stages_and_formulas():
    cfg = AgentConfig()
    sched = TriStageSchedule(cfg)
    stages = [sched(e).stage for e in range(31)]
    assert stages[:15] == [1] * 15
    assert [e for e in range(15, 31) if stages[e] == 2] == [15, 20, 25, 30]
    assert sched.tau(0) == 20.0 and sched.tau(9) == 20.0
    assert sched.tau(10) == pytest.approx(18.0) and sched.tau(25) == pytest.approx(16.2)
    assert sched.tau(1000) == cfg.tau_min
    for e in (0, 7, 15, 33, 120):
        assert sched(e).alpha == pytest.approx(1 - math.exp(-e / sched.tau(e)))
    assert sched(0).alpha == 0.0
    topk = TriStageSchedule(dataclasses.replace(cfg, selection="topk"))
    assert all(topk(e).stage == 1 for e in range(40))


def test_model_stage_hook_reaches_the_agents():
    from a2si_core.model.a2si import A2SI
    model = A2SI(make_config("live", "M8"))
    model.set_agent_stage(2)
    assert model.agents.stage == 2
    with pytest.raises(ValueError, match="stage"):
        model.set_agent_stage(4)
    A2SI(make_config("live", "M1")).set_agent_stage(2)   # no agents: a no-op


@pytest.mark.parametrize("cls", [ReliableAgentsInteraction, BaselineTransformer])
def test_interaction_shapes_and_gradients(cls):
    cfg = InteractionConfig(d_model=D, num_heads=HEADS, ffn_dim=FFN)
    module = cls(cfg)
    img, pcd = _feats(m=50, n=37)
    img.requires_grad_(True)
    args = (img, pcd, torch.randn(12, D)) if cls is ReliableAgentsInteraction else (img, pcd)
    out_i, out_p = module(*args)
    assert out_i.shape == (50, D) and out_p.shape == (37, D)
    out_p.sum().backward()              # the cloud's output depends on the image
    assert img.grad.abs().sum() > 0


def test_rai_agent_weight_suppresses_an_agent():
    torch.manual_seed(0)
    module = ReliableAgentsInteraction(InteractionConfig(d_model=D, num_heads=HEADS, ffn_dim=FFN))
    img, pcd = _feats()
    agents = torch.randn(4, D)
    full = module(img, pcd, agents, torch.zeros(4))
    muted = module(img, pcd, agents, torch.tensor([0.0, 0.0, 0.0, -1e4]))
    three = module(img, pcd, agents[:3], torch.zeros(3))
    assert not torch.allclose(full[0], muted[0], atol=1e-4)
    # an agent with ~zero weight is never read back, so the tokens equal a 3-agent run
    assert torch.allclose(muted[0], three[0], atol=1e-4)
    assert torch.allclose(muted[1], three[1], atol=1e-4)


# Paper Table 2: (Phase, RAI, Tri-stage, Top-k) check marks per variant.
TABLE_2 = {"M1": (0, 0, 0, 0), "M2": (1, 0, 0, 0), "M3": (0, 1, 0, 0), "M4": (0, 1, 0, 1),
           "M5": (0, 1, 1, 0), "M6": (1, 1, 0, 0), "M7": (1, 1, 0, 1), "M8": (1, 1, 1, 0)}


@pytest.mark.parametrize("variant", sorted(TABLE_2))
def test_variants_map_to_table_2_flags_and_modules(variant):
    from a2si_core.model.a2si import A2SI
    from a2si_core.model.phase import PhaseMapExtractor
    phase, rai, tri, topk = map(bool, TABLE_2[variant])
    for preset in ("live", "paper"):
        cfg = make_config(preset, variant)
        assert cfg.variant == variant and cfg.phase.enabled == phase
        assert cfg.interaction.kind == ("rai" if rai else "transformer")
        if rai:
            assert cfg.agents.selection == ("tri_stage" if tri else "topk" if topk else "fixed")
    model = A2SI(make_config("live", variant))
    assert isinstance(model.phase, PhaseMapExtractor) == phase
    assert isinstance(model.interaction, ReliableAgentsInteraction) == rai
    assert isinstance(model.interaction, BaselineTransformer) == (not rai)
    if rai:
        pool = model.agents.pool_size
        assert pool == (model.cfg.agents.pool_size if (tri or topk) else model.cfg.agents.num_agents)
    else:
        assert model.agents is None
    with pytest.raises(ValueError, match="unknown variant 'M9'"):
        make_config("live", "M9")
