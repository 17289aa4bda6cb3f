"""The notebooks' per-profile budgets (``config.BUDGETS``): one place, the sizes the notebooks used."""
import pytest

from garnet_lib.config import BUDGETS, PROFILES, NotebookBudget, budget, get_profile


@pytest.mark.parametrize("name", PROFILES)
def test_budget_lengths_follow_ours_iterations(name):
    b, it = budget(name), get_profile(name).train.iterations
    assert b.pretrain_depth(it) == 16 * it
    assert b.segmentation_iterations(it) == max(1, 2 * it // 3)
    assert b.noise_iterations(it) == max(1, it // 3)


def test_short_runs_keep_their_floors():
    b = budget("smoke")
    assert b.segmentation_iterations(1) == 1 and b.noise_iterations(2) == 1


def test_profiles_differ_where_the_notebooks_did():
    assert (budget("smoke").visibility_scenes, budget("cpu").visibility_scenes) == (3, 24)
    assert (budget("smoke").data_workers, budget("cpu").data_workers) == (1, 2)
    assert [BUDGETS[p].policy_episodes for p in PROFILES] == [16, 2560, 40000]  # issue 31: at least 4x 640
    assert budget("cpu").policy_test_scenes >= 48 and budget("cpu").policy_first_views >= 3


def test_bad_budgets_are_refused():
    with pytest.raises(ValueError, match="unknown profile"):
        budget("laptop")
    with pytest.raises(ValueError, match="policy_episodes"):
        NotebookBudget(policy_episodes=0)
