"""Ensemble: the stacked forward equals the loop; tempering, weights and mode order."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers_models import SIZES, stats

from models.ensemble import Ensemble
from models.mixture import TrajectoryMixture
from models.presets import get_preset
from models.wayformer import Wayformer
from scenes.random_examples import random_batch

SIZE = SIZES["full"]


def _members(presets: list[str], seed: int = 0) -> list[Wayformer]:
    torch.manual_seed(seed)
    return [Wayformer(get_preset(p), SIZE, stats(SIZE)).eval() for p in presets]


def _assert_close(a: TrajectoryMixture, b: TrajectoryMixture, atol: float = 1e-5) -> None:
    # Stacked matmuls sum in another order than K separate ones: equal up to float rounding.
    for x, y in [(a.logits, b.logits), (a.mean, b.mean), (a.log_std, b.log_std)]:
        assert x.shape == y.shape
        assert torch.allclose(x, y, atol=atol), (x - y).abs().max()


def test_stacked_forward_equals_the_loop() -> None:
    members = _members(["tiny", "student", "tiny", "tiny"])
    batch = random_batch(SIZE, 3)
    stacked = Ensemble(members, tau=2.0, weights=[1, 2, 3, 4], stack=True)
    looped = Ensemble(members, tau=2.0, weights=[1, 2, 3, 4], stack=False)
    assert stacked.groups == [[0, 2, 3], [1]]
    with torch.no_grad():
        _assert_close(stacked(batch), looped(batch))


def test_stacked_gradients_equal_the_loop() -> None:
    batch = random_batch(SIZE, 2)
    grads = []
    for stack in (True, False):
        members = _members(["tiny"] * 3, seed=1)
        out = Ensemble(members, stack=stack)(batch)
        (out.mean.square().mean() + out.logits.square().mean()).backward()
        grads.append(torch.cat([p.grad.flatten() for m in members for p in m.parameters()]))
    assert torch.allclose(grads[0], grads[1], atol=1e-5)


def test_output_is_tempered_weighted_and_member_major() -> None:
    members = _members(["tiny", "student", "tiny"])
    batch = random_batch(SIZE, 2)
    with torch.no_grad():
        got = Ensemble(members, tau=8.0, weights=[0.5, 0.2, 0.3], stack=True)(batch)
        own = [m(batch).with_temperature(8.0) for m in members]
    _assert_close(got, TrajectoryMixture.combine(own, [0.5, 0.2, 0.3]))
    assert got.num_modes == sum(m.config.num_modes for m in members)
    # member k's modes carry total probability w_k
    assert torch.allclose(got.probs()[:, 6:12].sum(-1), torch.tensor(0.2), atol=1e-6)


def test_members_with_equal_shapes_but_other_hyperparameters_are_not_stacked() -> None:
    # Same parameter shapes, different head split: stacking them would run both with one split.
    cfg = get_preset("tiny")
    members = [
        Wayformer(cfg, SIZE, stats(SIZE)),
        Wayformer(dataclasses.replace(cfg, num_heads=4), SIZE, stats(SIZE)),
    ]
    ens = Ensemble([m.eval() for m in members], stack=True)
    assert ens.groups == [[0], [1]]
    batch = random_batch(SIZE, 2)
    with torch.no_grad():
        own = [m(batch) for m in members]
        _assert_close(ens(batch), TrajectoryMixture.combine(own))


def test_stack_follows_member_weights_after_loading() -> None:
    members = _members(["tiny"] * 2)
    ens = Ensemble(members, stack=True)
    batch = random_batch(SIZE, 2)
    with torch.no_grad():
        before = ens(batch)
        members[1].load_state_dict(_members(["tiny"], seed=7)[0].state_dict())
        after = ens(batch)
        own = [m(batch) for m in members]
    _assert_close(after, TrajectoryMixture.combine(own))
    assert not torch.allclose(before.mean, after.mean)


def test_member_outputs_are_the_members_own_predictions() -> None:
    members = _members(["tiny", "tiny"])
    batch = random_batch(SIZE, 2)
    with torch.no_grad():
        outs = Ensemble(members, tau=4.0, stack=True).member_outputs(batch)
        for out, m in zip(outs, members, strict=True):
            _assert_close(out, m(batch))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tau": 0.0}, "tau"),
        ({"weights": [1.0]}, "weights"),
        ({"weights": [1.0, -1.0]}, "weights"),
        ({"weights": [0.0, 0.0]}, "weights"),
    ],
)
def test_bad_arguments_are_rejected(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Ensemble(_members(["tiny", "tiny"]), **kwargs)
    with pytest.raises(ValueError, match="members"):
        Ensemble([])
