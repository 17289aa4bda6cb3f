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


def test_unvisited_moves_are_the_mask_without_the_views_seen():
    sphere = ViewSphere()
    for v in range(sphere.n_views):
        seen = [v] + sphere.distinct_neighbors(v)[::2]
        got = sphere.unvisited_moves(v, seen)
        for k in range(len(ACTIONS)):
            assert got[k] == (sphere.action_mask(v)[k] and sphere.move(v, k) not in seen)
        assert (sphere.unvisited_moves(v) == sphere.action_mask(v)).all()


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

def test_a_revisit_is_refused_and_masked(env):
    up, down = ACTIONS.index((1, 0)), ACTIONS.index((-1, 0))
    ep = env.reset([0, 1], [MIDDLE_VIEW, MIDDLE_VIEW])
    r1 = env.step(ep, [up, up])
    assert r1[0] == ep.ious[0][1] - ep.ious[0][0]
    assert not bool(env.action_masks(ep)[0, down])  # back to the first view: masked
    with pytest.raises(ValueError, match="returns to visited view"):
        env.step(ep, [down, down])


def test_a_shared_start_is_one_gru_step_and_the_same_episode(env):
    ep = env.reset([0, 0, 1, 0], [MIDDLE_VIEW, MIDDLE_VIEW, 3, MIDDLE_VIEW])
    assert ep.gru_steps == 2
    alone = env.reset([0], [MIDDLE_VIEW])
    for b in (1, 3):  # one shared step, copied
        assert torch.equal(ep.state[b], ep.state[0]) and ep.ious[b] == ep.ious[0]
    # the same step alone (a batch of one: fp32 sums in another order)
    torch.testing.assert_close(ep.state[0], alone.state[0], atol=1e-6, rtol=1e-5)
    assert ep.ious[0][0] == pytest.approx(alone.ious[0][0], abs=1e-3)
    assert torch.equal(ep.rgb[0], alone.rgb[0]) and torch.equal(ep.occupancy[3], alone.occupancy[0])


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

    sphere = env.sphere

    def n_paths(path, moves):  # walks of distinct views, counted on the sphere's own coordinates
        if moves == 0:
            return 1
        e, a = sphere.view_coords(path[-1])
        nxt = {sphere.view_index(e + de, a + da) for de, da in ACTIONS if 0 <= e + de < sphere.n_elev}
        return sum(n_paths(path + [w], moves - 1) for w in nxt if w not in path)

    assert len(tree.actions) == n_paths([MIDDLE_VIEW], 3)  # every valid path of a middle-ring first view
    assert len({tuple(a) for a in tree.actions}) == len(tree.actions)
    assert all(len(set(v)) == len(v) for v in tree.views)  # no view twice
    assert tree.gru_steps == sum(len(level["iou"]) for level in tree.levels)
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
        assert {"open-loop", "oneway", "greedy", "random"} <= set(res["iou"])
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


def test_oneway_is_horizontal_or_vertical_and_every_plan_is_a_valid_walk(env):
    sphere = env.sphere
    assert sorted(ACTIONS[a] for a in P.ONEWAY_DIRECTIONS) == [(-1, 0), (0, -1), (0, 1), (1, 0)]
    up = ACTIONS.index((1, 0))
    views = [MIDDLE_VIEW]
    for a in P.oneway_actions(sphere, MIDDLE_VIEW, up, 3):
        views.append(sphere.move(views[-1], a))
    rings = [sphere.view_coords(v)[0] for v in views]
    assert rings == [1, 2, 2, 1] and len(set(views)) == 4  # up, blocked: a step of azimuth, then down
    for first in range(sphere.n_views):
        for plan in [(a,) for a in range(8)] + [(0, 1, 2), (7, 7, 7), (1, 0, 1)]:
            acts = P.planned_actions(sphere, first, plan, 3)
            walk = [first]
            for a in acts:
                assert sphere.action_mask(walk[-1])[a]
                walk.append(sphere.move(walk[-1], a))
            assert len(set(walk)) == 4


def test_open_loop_is_the_best_fixed_plan_by_brute_force(env):
    trees = [P.search_tree(env, s, v) for s, v in ((0, MIDDLE_VIEW), (1, 3), (2, 40))]
    best = P.best_open_loop(trees, env.sphere)
    scores = {}
    for plan in np.ndindex(8, 8, 8):
        scores[plan] = np.mean([t.ious[t.lookup(P.planned_actions(env.sphere, t.first_view, plan))][-1] for t in trees])
    assert best["final_iou"] == pytest.approx(max(scores.values()))
    assert scores[tuple(best["plan"])] == pytest.approx(best["final_iou"])


def _tree_with_features(env, scene, first):
    return P.search_tree(env, scene, first, features=P.memory_features)


def test_the_exact_objective_is_the_expectation_over_every_path(env):
    """tree_value's dynamic programme equals the sum over the tree's paths of the product of the
    policy's move probabilities times the path's final IoU, and best_moves leads to the oracle."""
    tree = _tree_with_features(env, 0, MIDDLE_VIEW)
    feats = np.asarray(tree.features[0])
    assert feats.shape == (1, PROFILE.model.gru_channels * P.POOL ** 3)
    torch.manual_seed(0)
    pol = P.TreePolicyNet(feats.shape[1], P.pose_inputs(env.sphere, tree.levels[0]["views"], 3)[0].shape[1], 32)
    value = float(P.tree_value(pol, tree, env.sphere).detach())
    total = 0.0
    with torch.no_grad():
        for path, acts, ious in zip(tree.views, tree.actions, tree.ious):
            prob = 1.0
            for d in range(3):
                node = int(np.flatnonzero((tree.levels[d]["views"] == path[:d + 1]).all(1))[0])
                f = torch.from_numpy(np.asarray(tree.features[d][node:node + 1], np.float32))
                pose, valid = P.pose_inputs(env.sphere, path[None, :d + 1], 3)
                logp, _ = P.masked_distribution(pol(f, torch.from_numpy(pose)), torch.from_numpy(valid))
                prob *= float(logp[0, acts[d]].exp())
            total += prob * ious[-1]
    assert value == pytest.approx(total, rel=1e-5)
    moves = P.best_moves(tree)
    assert moves[0][0] == tree.actions[tree.oracle(), 0] or \
        tree.ious[tree.actions[:, 0] == moves[0][0], -1].max() == tree.ious[:, -1].max()


def test_a_tree_policy_learns_the_trees_it_is_trained_on(env):
    trees = [_tree_with_features(env, s, v) for s, v in ((0, MIDDLE_VIEW), (1, MIDDLE_VIEW), (2, 3))]
    cfg = P.TreePolicyConfig(steps=60, batch_trees=3, eval_every=20, hidden=32, lr=3e-3)
    untrained = P.TreePolicyNet(trees[0].features[0].shape[1], 5 + 3 + 8, 32)
    torch.manual_seed(0)
    start = float(np.mean([float(P.tree_value(untrained, t, env.sphere).detach()) for t in trees]))
    pol, hist = P.fit_tree_policy(trees, trees, env.sphere, cfg, seed=0, progress=False)
    trained = float(np.mean([float(P.tree_value(pol, t, env.sphere).detach()) for t in trees]))
    assert trained > start and hist["best_step"] in hist["check_step"]
    assert P.mean_final_iou(pol, trees, env.sphere) == pytest.approx(max(hist["val_iou"]))
    again, _ = P.fit_tree_policy(trees, trees, env.sphere, cfg, seed=0, progress=False)
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in pol.state_dict().items())  # seeded
    choice = P.tree_choice(pol, trees[0], env.sphere)
    assert pol.choose_path(trees[0], env.sphere) == choice


def test_tree_policies_are_stored_and_read_back_without_a_training_tree(env, cache, monkeypatch):
    from garnet_lib.policy import notebook as NB

    loads = []

    def fake_make_envs(profile, model, env_name, amp="auto", splits=("train", "val", "test")):
        loads.append(splits)
        return {"train": env}

    monkeypatch.setattr(NB, "make_envs", fake_make_envs)
    cfg = P.TreePolicyConfig(steps=8, batch_trees=2, eval_every=4, hidden=16)
    kw = dict(train_scenes=2, train_first_views=1, val_scenes=1, val_first_views=1, n_views=3, seed=0,
              progress=False)
    first = P.fit_tree_policies(PROFILE, env.model, "multi", "abc@1", env, [0, 1], cfg, **kw)
    assert not first["reused"] and loads == [("train",)] and first["trees"] == {"train": 2, "val": 1}
    run = P.tree_policy_run_config(PROFILE, "multi", "abc@1", cfg, [0, 1], env.threshold,
                                   {"train": [2, 1, 0], "val": [1, 1, 1], "n_views": 3})
    path = P.tree_policy_path(run)
    assert path.exists() and path.parent.name.startswith("smoke-multi-tree-policy-")
    again = P.fit_tree_policies(PROFILE, env.model, "multi", "abc@1", env, [0, 1], cfg, **kw)
    assert again["reused"] and loads == [("train",)]  # neither the training split nor a tree again
    assert again["objective"] == first["objective"] and again["val_iou"] == first["val_iou"]
    tree = P.search_tree(env, 0, MIDDLE_VIEW, 3, features=P.memory_features)
    for s in (0, 1):
        (p1, h1), (p2, h2) = first["policies"][s], again["policies"][s]
        assert h1 == h2 and all(torch.equal(v, p2.state_dict()[k]) for k, v in p1.state_dict().items())
        assert p1.choose_path(tree, env.sphere) == p2.choose_path(tree, env.sphere)
    # another reconstruction is another identity: a fit of its own, never the stored one
    other = P.fit_tree_policies(PROFILE, env.model, "multi", "abc@2", env, [0, 1], cfg, **kw)
    assert not other["reused"] and len(loads) == 2
    # a file whose stored identity differs from its folder's is refused
    state = torch.load(path, weights_only=True)
    state["config"] = dict(state["config"], seeds=[5])
    torch.save(state, path)
    with pytest.raises(CheckpointMismatchError, match="tree policies"):
        P.fit_tree_policies(PROFILE, env.model, "multi", "abc@1", env, [0, 1], cfg, **kw)
    # a truncated file is moved aside with a warning and the fit runs again
    path.write_bytes(b"not a torch file")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        redo = P.fit_tree_policies(PROFILE, env.model, "multi", "abc@1", env, [0, 1], cfg, **kw)
    assert not redo["reused"] and path.with_name(path.name + ".corrupt").exists()
    assert redo["objective"] == first["objective"] and redo["val_iou"] == first["val_iou"]


# -- REINFORCE ------------------------------------------------------------------------------------

def test_reinforce_finds_the_best_arm_of_a_toy_bandit():
    """8 arms with known mean rewards; the best arm overall (index 5) is masked, so the answer is
    the best *valid* arm, index 3."""
    means = torch.tensor([0.1, 0.2, 0.25, 0.6, 0.3, 0.9, 0.4, 0.45])
    mask = torch.tensor([True, True, True, True, True, False, True, True])
    g = torch.Generator().manual_seed(0)
    theta = torch.zeros(8, requires_grad=True)
    opt = torch.optim.Adam([theta], lr=0.05)
    picked = []
    for _ in range(300):
        logp, ent = P.masked_distribution(theta.expand(32, 8), mask.expand(32, 8))
        a = torch.multinomial(logp.detach().exp(), 1, generator=g)[:, 0]
        picked.append(a)
        r = means[a] + 0.3 * torch.randn(32, generator=g)
        loss, _ = P.reinforce_loss(logp.gather(1, a[:, None]), ent[:, None], r[:, None], 4, 0.01)
        opt.zero_grad()
        loss.backward()
        opt.step()
    probs = P.masked_distribution(theta[None], mask[None])[0].exp()[0]
    assert int(probs.argmax()) == 3 and probs[3] > 0.9
    assert not (torch.cat(picked) == 5).any()


def test_leave_one_out_baseline_is_the_mean_of_the_others():
    g = torch.tensor([[1.0, 0.5], [2.0, 0.0], [4.0, 1.0], [0.0, 3.0], [1.0, 1.0], [3.0, 2.0]])
    adv = P.leave_one_out(g, 3)
    for i in range(6):
        grp = range(3 * (i // 3), 3 * (i // 3) + 3)
        others = torch.stack([g[j] for j in grp if j != i]).mean(0)
        torch.testing.assert_close(adv[i], g[i] - others)
    torch.testing.assert_close(P.leave_one_out(g + 7.0, 3), adv)  # a scene's difficulty cancels
    with pytest.raises(ValueError, match="group"):
        P.leave_one_out(g, 4)


def test_returns_are_reverse_cumulative_sums():
    r = torch.tensor([[0.1, 0.0, 0.3], [0.0, 0.2, -0.1]])
    torch.testing.assert_close(P.returns_of(r), torch.tensor([[0.4, 0.3, 0.3], [0.1, 0.1, -0.1]]))


def test_seeded_training_is_reproducible_and_checkpointed(env, cache):
    cfg = P.PolicyConfig(episodes=16, batch_episodes=8, group=2)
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
                                           ({"amp": "fp8"}, "amp"), ({"group": 1}, "group"),
                                           ({"batch_episodes": 6, "group": 4}, "multiple of group")])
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


def test_episodes_that_choose_alike_share_their_steps(env):
    """Four episodes of one start: two pairs choose alike, so a step costs two GRU steps, and each
    pair's states, images and IoUs are those of one episode played alone (up to fp32 batch order)."""
    up, right, left = ACTIONS.index((1, 0)), ACTIONS.index((0, 1)), ACTIONS.index((0, -1))
    ep = env.reset([0] * 4, [MIDDLE_VIEW] * 4)
    r = env.step(ep, [up, right, up, right])
    assert ep.gru_steps == 1 + 2
    assert torch.equal(ep.state[0], ep.state[2]) and torch.equal(ep.rgb[1], ep.rgb[3]) and r[0] == r[2]
    env.step(ep, [right, right, left, right])   # the first pair splits: (up, right) and (up, left)
    assert ep.gru_steps == 1 + 2 + 3 and torch.equal(ep.state[1], ep.state[3])
    alone = env.reset([0], [MIDDLE_VIEW])
    env.step(alone, [up])
    env.step(alone, [left])
    torch.testing.assert_close(ep.state[2], alone.state[0], atol=1e-6, rtol=1e-5)
    assert ep.ious[2] == pytest.approx(alone.ious[0], abs=1e-3)
    assert ep.views[2] == alone.views[0]
