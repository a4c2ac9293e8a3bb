"""Multi-head (bootstrap) Wayformers: E decoders over one encoder, trained on their own
resamples, ensembled head by head as if each were a separately trained member."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from helpers_models import SIZES, stats

from losses.groundtruth import bootstrap_loss, bootstrap_weights, groundtruth_loss
from models.aggregate import aggregate
from models.ensemble import Ensemble
from models.flops import forward_flops
from models.mixture import TrajectoryMixture
from models.presets import get_preset
from models.wayformer import Wayformer
from scenes.random_examples import random_batch

SIZE = SIZES["full"]


def _model(heads: int, preset: str = "tiny", seed: int = 0) -> Wayformer:
    torch.manual_seed(seed)
    return Wayformer(replace(get_preset(preset), ensemble_heads=heads), SIZE, stats(SIZE))


def _close(a: TrajectoryMixture, b: TrajectoryMixture, atol: float = 1e-5) -> None:
    for x, y in [(a.probs(), b.probs()), (a.mean, b.mean), (a.log_std, b.log_std)]:
        torch.testing.assert_close(x, y, atol=atol, rtol=0)


def _head_as_model(model: Wayformer, head: int) -> Wayformer:
    """A single-head Wayformer with `model`'s encoder and its head `head`'s decoder."""
    n = model.config.num_modes
    state = {}
    for name, value in model.state_dict().items():
        if name == "mode_queries":
            state[name] = value[head * n : (head + 1) * n]
        elif not name.startswith("decoders."):
            state[name] = value
        elif name.startswith(f"decoders.{head}."):
            state["decoders.0." + name.split(".", 2)[2]] = value
    single = Wayformer(replace(model.config, ensemble_heads=1), model.sizes, model.stats)
    single.load_state_dict(state)
    return single.eval()


def test_output_holds_every_head_and_splits_back() -> None:
    model = _model(3).eval()
    batch = random_batch(SIZE, 4)
    with torch.no_grad():
        out = model(batch)
    n = model.config.num_modes
    assert out.logits.shape == (4, 3 * n) and out.mean.shape == (4, 3 * n, SIZE.future, 2)
    heads = model.heads(out)
    assert len(heads) == 3 and all(h.num_modes == n for h in heads)
    for h in heads:  # each head's weights are its own, summing to 1; 1/E each in the output
        torch.testing.assert_close(h.probs().sum(-1), torch.ones(4))
    torch.testing.assert_close(out.probs().reshape(4, 3, n).sum(-1), torch.full((4, 3), 1 / 3))
    _close(TrajectoryMixture.combine(heads), out)
    # initialised at random, the heads start apart
    assert (heads[0].mean - heads[1].mean).abs().max() > 1e-3


def test_a_head_is_a_model_sharing_the_encoder() -> None:
    model = _model(2).eval()
    batch = random_batch(SIZE, 3)
    with torch.no_grad():
        heads = model.heads(model(batch))
        for e in range(2):
            _close(heads[e], _head_as_model(model, e)(batch))


def test_checkpoints_from_before_heads_load_as_head_zero() -> None:
    model = _model(1).eval()
    # the names a single decoder had at the top level before models had heads
    old = {k.replace("decoders.0.", ""): v for k, v in model.state_dict().items()}
    assert "traj_head.0.weight" in old and not any(k.startswith("decoders.") for k in old)
    fresh = _model(1, seed=1).eval()
    fresh.load_state_dict(old)
    batch = random_batch(SIZE, 2)
    with torch.no_grad():
        _close(fresh(batch), model(batch), atol=0)


def test_weighted_loss_counts_examples_as_duplicated_rows() -> None:
    model = _model(1).eval()
    batch = random_batch(SIZE, 4, seed=3)
    with torch.no_grad():
        pred = model(batch)
    fut, valid = batch["fut_xy"], batch["fut_valid"]
    weights = torch.tensor([2.0, 0.0, 1.0, 3.0])
    rows = torch.tensor([0, 0, 2, 3, 3, 3])
    resampled = TrajectoryMixture(pred.logits[rows], pred.mean[rows], pred.log_std[rows])
    torch.testing.assert_close(
        groundtruth_loss(pred, fut, valid, weights),
        groundtruth_loss(resampled, fut[rows], valid[rows]),
    )
    torch.testing.assert_close(
        groundtruth_loss(pred, fut, valid, torch.ones(4)), groundtruth_loss(pred, fut, valid)
    )


def test_bootstrap_weights_are_poisson_and_seeded() -> None:
    draw = bootstrap_weights(4, 20_000, torch.Generator().manual_seed(0))
    assert draw.shape == (4, 20_000) and bool((draw == draw.round()).all())
    assert abs(draw.mean().item() - 1.0) < 0.02 and abs(draw.var().item() - 1.0) < 0.05
    again = bootstrap_weights(4, 20_000, torch.Generator().manual_seed(0))
    assert torch.equal(draw, again)
    assert not torch.equal(draw[0], draw[1])  # every head its own resample


def _train(model: Wayformer, weights: list[torch.Tensor], batches: list[dict]) -> None:
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for w, batch in zip(weights, batches, strict=True):
        heads = model.heads(model(batch))
        loss = bootstrap_loss(heads, batch["fut_xy"], batch["fut_valid"], w)
        opt.zero_grad()
        loss.backward()
        opt.step()


@pytest.mark.parametrize("bootstrap", [True, False])
def test_bootstrap_resamples_pull_identical_heads_apart(bootstrap: bool) -> None:
    """Two heads that start equal stay equal when both see every example once, and drift apart
    when each sees its own resample: the resamples, not only the initialisation, make the
    heads differ."""
    model = _model(2).train()
    model.decoders[1].load_state_dict(model.decoders[0].state_dict())
    with torch.no_grad():
        n = model.config.num_modes
        model.mode_queries[n:] = model.mode_queries[:n]
    batches = [random_batch(SIZE, 16, seed=s) for s in range(15)]
    g = torch.Generator().manual_seed(0)
    weights = [bootstrap_weights(2, 16, g) if bootstrap else torch.ones(2, 16) for _ in batches]
    _train(model, weights, batches)
    model.eval()
    with torch.no_grad():
        a, b = model.heads(model(random_batch(SIZE, 8, seed=99)))
    gap = (a.mean - b.mean).abs().max().item()
    if bootstrap:
        assert gap > 1e-2
    else:
        assert gap < 1e-5


def test_ensemble_treats_each_head_as_a_member() -> None:
    multi, single = _model(2).eval(), _model(1, seed=5).eval()
    with torch.no_grad():  # residuals of metres, not centimetres: no near-ties in aggregation
        for model in (multi, single):
            for head in model.decoders:
                head.traj_head[-1].weight.mul_(30.0)
    batch = random_batch(SIZE, 5)
    with torch.no_grad():
        # heads tempered one by one; a member's weight w_k split evenly over its heads
        got = Ensemble([multi, single], tau=4.0, weights=[1.0, 2.0])(batch)
        heads = [_head_as_model(multi, e) for e in range(2)]
        want = Ensemble([*heads, single], tau=4.0, weights=[0.5, 0.5, 2.0])(batch)
        _close(got, want)
        # and aggregate as those members would
        _close(aggregate(got, 6), aggregate(want, 6), atol=1e-4)


def test_flops_count_the_shared_encoder_once() -> None:
    batch = random_batch(SIZE, 2)
    one, two, four = (forward_flops(_model(e, "cpu_teacher"), batch) for e in (1, 2, 4))
    head = two - one
    assert 0 < head < one  # a head costs less than the whole model
    assert four == pytest.approx(one + 3 * head)  # linear in E: the encoder counted once


def test_a_single_head_model_lists_its_parameters_in_the_order_it_had_before_heads() -> None:
    """The optimiser and the gradient-norm clip walk the parameters in this order, and a clip
    that sums in another order rounds differently, which training amplifies into another model:
    the model's own parameters first (mode queries last among them), then its modules, the one
    decoder's right after the encoder, as before heads existed."""
    names = [n for n, _ in _model(1).named_parameters()]
    assert names[:4] == ["time_embedding", "null_token", "latents", "mode_queries"]
    last_encoder = max(i for i, n in enumerate(names) if n.startswith("encoder."))
    head = names[last_encoder + 1 :]
    assert head and all(n.startswith("decoders.0.") for n in head)
    stripped = [n.removeprefix("decoders.0.").split(".")[0] for n in head]
    assert list(dict.fromkeys(stripped)) == ["decoder", "out_norm", "logit_head", "traj_head"]
