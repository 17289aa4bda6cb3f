"""Active view selection (garnet_lib.policy): the mask, the environment, the exhaustive search
against brute force, REINFORCE on a toy bandit with a known answer, seeding, checkpoints, errors.

Everything runs on a randomly initialized smoke-size ``grnn`` over synthetic scenes (no rendering),
in fp32 (``amp="off"``), at a threshold near the untrained model's output, so that IoUs differ
between trajectories.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from garnet_lib import policy as P
from garnet_lib.camera import ACTIONS, ViewSphere
from garnet_lib.checkpoints import CheckpointMismatchError
from garnet_lib.config import get_profile
from garnet_lib.testing import brute_force_final_iou
from garnet_lib.data import ViewSequenceDataset
from garnet_lib.models import build_model
from garnet_lib.models.policy import PolicyNet

PROFILE = get_profile("smoke")
MIDDLE_VIEW = 18 + 5  # elevation ring 1 (of 0..2): all 8 moves valid


def synthetic_arrays(n_scenes: int = 3, seed: int = 0) -> dict:
    """Arrays in the layout of :meth:`SplitCache.load`: random images, a disc of depth and mask,
    a random box of occupancy per view frame."""
    d = PROFILE.data
    rng = np.random.default_rng(seed)
    V, H, S = ViewSphere.from_config(d).n_views, d.image_size, d.grid_size
    yy, xx = np.mgrid[:H, :H]
    disc = ((yy - H / 2) ** 2 + (xx - H / 2) ** 2) < (H / 3) ** 2
    labels = np.zeros((n_scenes, V, S, S, S), np.uint8)
    for i in range(n_scenes):
        for v in range(V):
            lo = rng.integers(2, S // 2, size=3)
            labels[i, v, lo[0]:lo[0] + S // 3, lo[1]:lo[1] + S // 3, lo[2]:lo[2] + S // 3] = 1
    depth = np.where(disc, 2.0 + 0.2 * rng.standard_normal((n_scenes, V, H, H)), 0.0).astype(np.float16)
    return {"rgb": rng.integers(0, 256, (n_scenes, V, H, H, 3), dtype=np.uint8), "depth": depth,
            "instance": np.broadcast_to(disc, (n_scenes, V, H, H)).astype(np.uint8),
            "labels": labels, "labels_world": labels[:, 0], "categories": np.tile(np.int8([3, 4]), (n_scenes, 1))}


@pytest.fixture(scope="module")
def env():
    torch.manual_seed(0)
    model = build_model("grnn", PROFILE).eval()
    ds = ViewSequenceDataset(synthetic_arrays(), PROFILE.data)
    e = P.ActiveEnv(model, ds, 0.5, amp="off")
    # a threshold at the median of the untrained model's probabilities: IoUs differ between paths
    ep = e.reset([0], [MIDDLE_VIEW])
    x, _ = e.view_inputs(0, [MIDDLE_VIEW], MIDDLE_VIEW)
    _, logits = e.advance(x, None)
    e.threshold = float(torch.sigmoid(logits).median())
    del ep
    return e


@pytest.fixture
def cache(isolated_cache):
    return isolated_cache


# -- the mask --------------------------------------------------------------------------------------

def test_action_mask_is_the_move_that_move_would_clamp():
    sphere = ViewSphere()
    for v in range(sphere.n_views):
        e, a = sphere.view_coords(v)
        mask = sphere.action_mask(v)
        for k, (de, da) in enumerate(ACTIONS):
            assert mask[k] == (0 <= e + de < sphere.n_elev)
        reached = [sphere.move(v, k) for k in np.flatnonzero(mask)]
        assert len(set(reached)) == len(reached) and v not in reached  # distinct, never a repeat
        assert set(reached) == set(sphere.distinct_neighbors(v))
        assert mask.sum() == (8 if e == 1 else 5)


def test_a_masked_move_is_refused_not_clamped(env):
    ep = env.reset([0], [3])  # bottom ring: "down" (action 1) leaves the sphere
    with pytest.raises(ValueError, match="leaves the sphere"):
        env.step(ep, [1])


def test_masked_moves_are_never_chosen_by_test_or_training(env, monkeypatch):
    sphere = env.sphere
    chosen = []
    real_step = P.ActiveEnv.step

    def recording_step(self, ep, actions):
        for v, a in zip(ep.current, np.asarray(actions)):
            e, _ = sphere.view_coords(v)
            chosen.append(0 <= e + ACTIONS[int(a)][0] < sphere.n_elev)  # independent of action_mask
        return real_step(self, ep, actions)

    monkeypatch.setattr(P.ActiveEnv, "step", recording_step)
    torch.manual_seed(1)
    pol = PolicyNet(PROFILE)
    with torch.no_grad():  # a policy that prefers the elevation moves: the mask has work to do
        pol.head[-1].bias.copy_(torch.tensor([5.0, 5.0, -5, -5, 4, 4, 4, 4]))
    firsts = np.arange(0, 54, 3)
    P.rollout(env, np.zeros(len(firsts), int), firsts, P.policy_chooser(pol))
    P.train_policy(env, PROFILE, "multi", 0, "test@0", P.PolicyConfig(episodes=16, batch_episodes=8), save=False,
                   progress=False)
    assert len(chosen) == 3 * len(firsts) + 3 * 16
    assert all(chosen)


def test_masked_distribution_gives_masked_moves_probability_zero():
    logits = torch.randn(4, 8, requires_grad=True)
    mask = torch.tensor([[True] * 8, [False, True] * 4, [True] + [False] * 7, [False] * 7 + [True]])
    logp, ent = P.masked_distribution(logits, mask)
    assert (logp.exp()[~mask] == 0).all()
    torch.testing.assert_close(logp.exp().sum(1), torch.ones(4))
    assert ent[2] == 0 and ent[3] == 0
    (logp[mask].sum() + ent.sum()).backward()
    assert torch.isfinite(logits.grad).all()


# -- the environment ---------------------------------------------------------------------------

def test_reward_of_a_revisit_is_exactly_zero(env):
    up, down = ACTIONS.index((1, 0)), ACTIONS.index((-1, 0))
    ep = env.reset([0, 1], [MIDDLE_VIEW, MIDDLE_VIEW])
    r1 = env.step(ep, [up, up])
    state = ep.state.clone()
    r2 = env.step(ep, [down, down])  # back to the first view
    assert (r2 == 0.0).all()
    assert torch.equal(ep.state, state)
    assert ep.ious[0][2] == ep.ious[0][1]
    assert r1[0] == ep.ious[0][1] - ep.ious[0][0]


def test_rollout_agrees_with_the_tree(env):
    tree = P.search_tree(env, 0, MIDDLE_VIEW)
    for a in range(8):
        acts = P.oneway_actions(env.sphere, MIDDLE_VIEW, a, 3)
        r = P.rollout(env, [0], [MIDDLE_VIEW], P.fixed_chooser(np.array([acts])))
        i = tree.lookup(acts)
        np.testing.assert_allclose(r["ious"][0], tree.ious[i], atol=1e-6)
        assert list(r["views"][0]) == list(tree.views[i])


# -- the exhaustive search -----------------------------------------------------------------------

def test_prefix_sharing_search_equals_brute_force(env):
    tree = P.search_tree(env, 1, MIDDLE_VIEW, chunk=48)

    def n_paths(e, moves):  # valid action sequences, counted from the elevation ring alone
        if moves == 0:
            return 1
        return sum(n_paths(e + de, moves - 1) for de, _ in ACTIONS if 0 <= e + de < 3)

    assert len(tree.actions) == n_paths(1, 3) == 296  # every valid path of a middle-ring first view
    assert len({tuple(a) for a in tree.actions}) == len(tree.actions)
    assert tree.gru_steps <= 1 + 8 + 64 + 512
    brute = brute_force_final_iou(env, tree)
    assert np.ptp(brute) > 1e-4  # the paths really differ
    # fp32 convolutions over different batch sizes differ by ~1e-7, which can flip a voxel whose
    # probability sits at the threshold (here the median): allow a rare one-voxel difference only
    diff = np.abs(tree.ious[:, -1] - brute)
    assert diff.max() < 5e-4 and (diff > 1e-9).mean() < 0.02
    assert abs(tree.ious[tree.oracle(), -1] - brute.max()) < 5e-4


def test_exhaustive_oracle_is_never_worse_than_any_policy(env):
    torch.manual_seed(2)
    pols = {"policy": PolicyNet(PROFILE)}
    for first in (3, MIDDLE_VIEW):
        res = P.evaluate_policies(env, [2], np.array([[first]]), pols, oneway=2, n_random=10, n_oracle_samples=30,
                                  progress=False)
        best = res["iou"]["oracle"][0, -1]
        for name, v in res["iou"].items():
            assert v[0, -1] <= best + 1e-9, name
        for a in range(8):  # every oneway direction, by rollout
            acts = P.oneway_actions(env.sphere, first, a, 3)
            r = P.rollout(env, [2], [first], P.fixed_chooser(np.array([acts])))
            assert r["ious"][0, -1] <= best + 1e-6


def test_greedy_takes_the_best_immediate_gain(env):
    tree = P.search_tree(env, 0, MIDDLE_VIEW)
    g = tree.greedy()
    assert tree.ious[g, 1] == tree.ious[:, 1].max()
    same_first = tree.actions[:, 0] == tree.actions[g, 0]
    assert tree.ious[g, 2] == tree.ious[same_first, 2].max()


# -- REINFORCE ------------------------------------------------------------------------------------

def test_reinforce_finds_the_best_arm_of_a_toy_bandit():
    """8 arms with known mean rewards; the best arm overall (index 5) is masked, so the answer is
    the best *valid* arm, index 3."""
    means = torch.tensor([0.1, 0.2, 0.25, 0.6, 0.3, 0.9, 0.4, 0.45])
    mask = torch.tensor([True, True, True, True, True, False, True, True])
    g = torch.Generator().manual_seed(0)
    theta = torch.zeros(8, requires_grad=True)
    opt = torch.optim.Adam([theta], lr=0.05)
    base = P.RunningBaseline(1)
    picked = []
    for _ in range(300):
        logp, ent = P.masked_distribution(theta.expand(32, 8), mask.expand(32, 8))
        a = torch.multinomial(logp.detach().exp(), 1, generator=g)[:, 0]
        picked.append(a)
        r = means[a] + 0.3 * torch.randn(32, generator=g)
        loss, _ = P.reinforce_loss(logp.gather(1, a[:, None]), ent[:, None], r[:, None], base, 0.01)
        opt.zero_grad()
        loss.backward()
        opt.step()
    probs = P.masked_distribution(theta[None], mask[None])[0].exp()[0]
    assert int(probs.argmax()) == 3 and probs[3] > 0.9
    assert not (torch.cat(picked) == 5).any()


def test_returns_are_reverse_cumulative_sums():
    r = torch.tensor([[0.1, 0.0, 0.3], [0.0, 0.2, -0.1]])
    torch.testing.assert_close(P.returns_of(r), torch.tensor([[0.4, 0.3, 0.3], [0.1, 0.1, -0.1]]))


def test_seeded_training_is_reproducible_and_checkpointed(env, cache):
    cfg = P.PolicyConfig(episodes=16, batch_episodes=8)
    a, ha = P.train_policy(env, PROFILE, "multi", 3, "recon@1", cfg, save=False, progress=False)
    b, hb = P.train_policy(env, PROFILE, "multi", 3, "recon@1", cfg, save=False, progress=False)
    c, _ = P.train_policy(env, PROFILE, "multi", 4, "recon@1", cfg, save=False, progress=False)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    assert ha["return"] == hb["return"] and ha["loss"] == hb["loss"]
    assert any(not torch.equal(v, c.state_dict()[k]) for k, v in a.state_dict().items())
    # saved once finished, then reused; another identity never reuses it
    s, hs = P.train_policy(env, PROFILE, "multi", 3, "recon@1", cfg, progress=False)
    path = hs["meta"]["checkpoint"]
    assert str(cache) in path and not hs["meta"]["reused"]
    r, hr = P.train_policy(env, PROFILE, "multi", 3, "recon@1", cfg, progress=False)
    assert hr["meta"]["reused"]
    for k, v in s.state_dict().items():
        assert torch.equal(v, r.state_dict()[k])
    _, ho = P.train_policy(env, PROFILE, "multi", 3, "recon@2", cfg, progress=False)
    assert ho["meta"]["checkpoint"] != path and not ho["meta"]["reused"]
    state = torch.load(path, weights_only=True)
    state["config"]["seed"] = 99  # a file whose stored identity differs from its name
    torch.save(state, path)
    with pytest.raises(CheckpointMismatchError):
        P.train_policy(env, PROFILE, "multi", 3, "recon@1", cfg, progress=False)
    # a file that would run code when unpickled is refused before anything of it runs
    state["config"]["seed"] = 3
    state["payload"] = _RunsCodeWhenUnpickled()
    torch.save(state, path)
    with pytest.raises(CheckpointMismatchError, match="more than tensors and plain data"):
        P.train_policy(env, PROFILE, "multi", 3, "recon@1", cfg, progress=False)
    assert not _RunsCodeWhenUnpickled.ran


class _RunsCodeWhenUnpickled:
    ran = False

    def __reduce__(self):
        return (_mark_ran, ())


def _mark_ran():
    _RunsCodeWhenUnpickled.ran = True
    return None


# -- bad inputs ----------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [({"batch_episodes": 1}, "batch_episodes"), ({"episodes": 0}, "episodes"),
                                           ({"lr": -1.0}, "lr"), ({"entropy_weight": -0.1}, "entropy_weight"),
                                           ({"amp": "fp8"}, "amp"), ({"baseline_momentum": 1.0}, "momentum")])
def test_bad_policy_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        P.PolicyConfig(**kwargs)


def test_bad_inputs_raise_clear_errors(env):
    with pytest.raises(ValueError, match="first view 54 out of range"):
        env.reset([0], [54])
    with pytest.raises(ValueError, match="scene 9 out of range"):
        env.reset([9], [0])
    with pytest.raises(ValueError, match="same length"):
        env.reset([0, 1], [0])
    ep = env.reset([0], [MIDDLE_VIEW])
    with pytest.raises(ValueError, match="indices in 0..7"):
        env.step(ep, [8])
    with pytest.raises(ValueError, match="threshold"):
        P.ActiveEnv(env.model, env.dataset, 1.5)
    with pytest.raises(ValueError, match="ViewSequenceDataset"):
        P.ActiveEnv(env.model, {"rgb": None}, 0.4)
    with pytest.raises(ValueError, match=r"\(B, 8\)"):
        P.masked_distribution(torch.zeros(2, 8), torch.ones(2, 7, dtype=torch.bool))
    with pytest.raises(ValueError, match="at least one valid"):
        P.masked_distribution(torch.zeros(1, 8), torch.zeros(1, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match="per_scene"):
        P.first_views(2, 0, 54)
    with pytest.raises(ValueError, match="action"):
        P.oneway_actions(env.sphere, 0, 9, 3)
    with pytest.raises(ValueError, match="not a valid trajectory"):
        P.search_tree(env, 0, 3).lookup([1, 1, 1])
    with pytest.raises(ValueError, match="seed"):
        P.train_policy(env, PROFILE, "multi", -1, "r@0", save=False, progress=False)


def test_make_envs_builds_only_the_splits_asked_for(cache):
    from garnet_lib.config import get_profile
    from garnet_lib.policy import make_envs

    smoke = get_profile("smoke")
    with pytest.raises(ValueError, match="splits must be some of"):
        make_envs(smoke, None, "multi", splits=("nope",))
    from garnet_lib.models import build_model

    envs = make_envs(smoke, build_model("grnn", smoke).eval(), "multi", splits=("val",))
    assert set(envs) == {"val"} and envs["val"].dataset.n_scenes == smoke.data.n_val["multi"]
