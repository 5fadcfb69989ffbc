"""GAE and the PPO loss on inputs whose answer is known."""

from __future__ import annotations

import pytest
import torch

from mimicgrasp.trainer.ppo import gae, ppo_loss


def test_gae_lambda_one_is_discounted_return_minus_value() -> None:
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [0.25], [0.125]])
    done = torch.tensor([[0.0], [0.0], [1.0]])
    adv, ret = gae(r, v, done, torch.tensor([99.0]), gamma=0.9, lam=1.0)
    expected_ret = torch.tensor([[1 + 0.9 * 2 + 0.81 * 3], [2 + 0.9 * 3], [3.0]])  # nothing past the end
    assert torch.allclose(ret, expected_ret)
    assert torch.allclose(adv, expected_ret - v)


def test_gae_lambda_zero_is_td_error_and_bootstraps_when_not_done() -> None:
    r = torch.tensor([[1.0, 1.0]])
    v = torch.tensor([[0.5, 0.5]])
    done = torch.tensor([[0.0, 1.0]])
    adv, _ = gae(r, v, done, torch.tensor([2.0, 2.0]), gamma=0.5, lam=0.0)
    assert torch.allclose(adv, torch.tensor([[1 + 0.5 * 2 - 0.5, 1 - 0.5]]))


def test_done_cuts_the_advantage_between_episodes() -> None:
    r = torch.tensor([[0.0], [10.0]])
    v = torch.zeros(2, 1)
    done = torch.tensor([[1.0], [0.0]])
    adv, _ = gae(r, v, done, torch.zeros(1), gamma=0.99, lam=0.95)
    assert adv[0, 0] == 0.0  # the reward of the next episode does not leak back


def test_clipping_exact_values() -> None:
    adv = torch.tensor([1.0, 3.0])  # normalised: -0.7071, +0.7071
    old = torch.zeros(2)
    new = torch.log(torch.tensor([1.5, 1.5]))
    loss, stats = ppo_loss(new, old, adv, torch.zeros(2), torch.zeros(2), torch.zeros(2), 0.2, 0.5, 0.0)
    n = 2**-0.5
    # sample 1 (adv -n): min(1.5 * -n, 1.2 * -n) = -1.5 n; sample 2 (adv +n): min(1.5 n, 1.2 n) = 1.2 n
    assert float(loss) == pytest.approx(-((-1.5 * n) + 1.2 * n) / 2, rel=1e-5)
    assert stats["loss/clip_frac"] == 1.0


def test_value_and_entropy_terms() -> None:
    z = torch.zeros(3)
    loss, stats = ppo_loss(
        z,
        z,
        torch.tensor([1.0, 2.0, 3.0]),
        torch.tensor([1.0, 1.0, 1.0]),
        z,
        torch.full((3,), 2.0),
        clip=0.2,
        value_coef=0.5,
        entropy_coef=0.1,
    )
    assert stats["loss/value"] == pytest.approx(0.5)
    assert float(loss) == pytest.approx(0.0 + 0.5 * 0.5 - 0.1 * 2.0, abs=1e-6)
