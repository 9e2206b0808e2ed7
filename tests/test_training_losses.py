"""Training losses: matching (positive + hardest negative), sparse, dense."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from aircode_server.training.losses import aircode_loss, dense_loss, matching_loss, sparse_loss


def _unit(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x, p=2, dim=-1)


def test_matching_loss_is_zero_for_perfect_separation():
    # One-hot descriptors: positives identical (S = 1), negatives orthogonal (S = 0 < 0.2).
    a = torch.eye(4, 8)
    parts = matching_loss(a, a.clone())
    assert float(parts["positive"]) == pytest.approx(0.0, abs=1e-7)
    assert float(parts["negative"]) == pytest.approx(0.0, abs=1e-7)


def test_matching_loss_is_positive_for_collapsed_descriptors():
    a = _unit(torch.ones(3, 8) + 0.01 * torch.randn(3, 8, generator=torch.Generator().manual_seed(0)))
    parts = matching_loss(a, a.clone())
    # All objects nearly parallel: the hardest negative is ~1, far above the 0.2 margin.
    assert float(parts["negative"]) > 0.7
    assert float(parts["positive"]) == pytest.approx(0.0, abs=1e-6)


def test_matching_loss_values_by_hand():
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    b = _unit(torch.tensor([[1.0, 1.0], [0.0, 1.0]]))
    parts = matching_loss(a, b)
    s = 1 / math.sqrt(2)
    # positive: object 0 has S = 1/sqrt2, object 1 has S = 1.
    assert float(parts["positive"]) == pytest.approx((1 - s) / 2, abs=1e-6)
    # hardest negatives per row of [a; b]: a0 -> b1 (0), a1 -> b0 (s), b0 -> a1 / b1 (s), b1 -> b0 (s)
    expected = (0 + 3 * (s - 0.2)) / 4
    assert float(parts["negative"]) == pytest.approx(expected, abs=1e-6)


def test_matching_loss_single_object_has_no_negative_and_bad_shapes_raise():
    a = _unit(torch.randn(1, 8))
    assert float(matching_loss(a, a)["negative"]) == 0.0
    with pytest.raises(ValueError, match=r"\(2, 8\)"):
        matching_loss(torch.zeros(3, 8), torch.zeros(2, 8))
    with pytest.raises(ValueError, match="at least one object"):
        matching_loss(torch.zeros(0, 8), torch.zeros(0, 8))


def test_matching_loss_gradient_separates_objects():
    torch.manual_seed(0)
    a = torch.nn.Parameter(torch.ones(4, 16) + 0.1 * torch.randn(4, 16))
    optimizer = torch.optim.Adam([a], lr=0.05)
    first = None
    for _ in range(60):
        d = _unit(a)
        loss = matching_loss(d, d)["negative"]
        first = float(loss.detach()) if first is None else first
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert first > 0.7
    assert float(matching_loss(_unit(a.detach()), _unit(a.detach()))["negative"]) < 0.1


def test_sparse_loss_falls_when_location_features_get_sparser():
    torch.manual_seed(0)
    dense = torch.rand(2, 5, 64) + 0.1
    sparse = dense.clone()
    sparse[..., 16:] = 0.0  # the same key-points touching a quarter of the positions
    mask = torch.ones(2, 5, dtype=torch.bool)
    assert float(sparse_loss(sparse, mask)) < float(sparse_loss(dense, mask))
    one_hot = torch.zeros(2, 5, 64)
    one_hot[..., 3] = 7.0
    # A one-hot unit vector has mean 1 / C: the minimum for a non-zero feature.
    assert float(sparse_loss(one_hot, mask)) == pytest.approx(1 / 64, rel=1e-6)


def test_sparse_loss_ignores_padding():
    location = torch.rand(1, 4, 32)
    mask = torch.tensor([[True, True, False, False]])
    padded = location.clone()
    padded[0, 2:] = torch.rand(2, 32) * 100  # garbage at padding must not count
    assert float(sparse_loss(padded, mask)) == pytest.approx(float(sparse_loss(location[:, :2], mask[:, :2])), rel=1e-6)
    with pytest.raises(ValueError, match=r"expected \(1, 4\)"):
        sparse_loss(location, torch.ones(1, 3, dtype=torch.bool))


def test_dense_loss_formula():
    torch.manual_seed(0)
    location = torch.rand(3, 6, 32)
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[1, 4:] = False
    pooled = torch.stack([location[b][mask[b]].sum(dim=0) for b in range(3)])
    expected = torch.clamp(0.3 - _unit(pooled).mean(dim=-1), min=0).mean()
    assert float(dense_loss(location, mask, delta=0.3)) == pytest.approx(float(expected), rel=1e-6)
    # Uniform usage of all C positions gives mean 1 / sqrt(C): the best possible value.
    uniform = torch.ones(1, 2, 16)
    assert float(dense_loss(uniform, torch.ones(1, 2, dtype=torch.bool), delta=0.3)) == pytest.approx(0.3 - 0.25, abs=1e-6)


def test_dense_loss_cannot_reach_zero_in_2048_dimensions():
    uniform = torch.ones(1, 3, 2048)
    loss = float(dense_loss(uniform, torch.ones(1, 3, dtype=torch.bool), delta=0.1))
    assert loss == pytest.approx(0.1 - 1 / math.sqrt(2048), abs=1e-6)
    assert loss > 0.07


def test_aircode_loss_weights_and_unknown_keys():
    torch.manual_seed(0)
    a, b = _unit(torch.randn(3, 16)), _unit(torch.randn(3, 16))
    location = torch.rand(6, 4, 16)
    mask = torch.ones(6, 4, dtype=torch.bool)
    parts = aircode_loss(a, b, location, mask, positive_weight=2.0, negative_weight=0.0, sparse_weight=3.0, dense_weight=0.5)
    expected = 2.0 * parts["positive"] + 3.0 * parts["sparse"] + 0.5 * parts["dense"]
    assert float(parts["total"]) == pytest.approx(float(expected), rel=1e-6)
    with pytest.raises(ValueError, match="unknown loss conf"):
        aircode_loss(a, b, location, mask, bogus=1.0)


def test_matching_loss_skips_the_pairs_marked_not_negative():
    # Objects 0 and 1 are nearly the same direction (a frame and an object inside it); 2 is apart.
    a = F.normalize(torch.tensor([[1.0, 0.0, 0.0], [0.9, 0.1, 0.0], [0.0, 0.0, 1.0]]), dim=-1)
    b = a.clone()
    plain = matching_loss(a, b)
    assert float(plain["negative"]) > 0.5  # 0 and 1 are each other's hardest negative
    mark = torch.zeros(3, 3, dtype=torch.bool)
    mark[0, 1] = mark[1, 0] = True
    skipped = matching_loss(a, b, not_negative=mark)
    # Now the hardest negative of every object is at cosine 0 (below the 0.2 margin).
    assert float(skipped["negative"]) == pytest.approx(0.0, abs=1e-6)
    assert float(skipped["positive"]) == pytest.approx(float(plain["positive"]))
    # Every other object excluded: no negative at all, not an infinite loss.
    alone = matching_loss(a[:2], b[:2], not_negative=torch.ones(2, 2, dtype=torch.bool))
    assert float(alone["negative"]) == 0.0
    with pytest.raises(ValueError, match="not_negative"):
        matching_loss(a, b, not_negative=torch.zeros(2, 2, dtype=torch.bool))
    total = aircode_loss(a, b, torch.rand(6, 4, 8), torch.ones(6, 4, dtype=torch.bool), not_negative=mark)
    assert float(total["negative"]) == pytest.approx(0.0, abs=1e-6)


def test_matching_loss_searches_the_hardest_negative_in_a_memory_of_earlier_batches():
    a = torch.eye(2, 4)  # two objects, perfectly separated in the batch
    b = a.clone()
    assert float(matching_loss(a, b)["negative"]) == pytest.approx(0.0, abs=1e-7)
    # An earlier batch held a descriptor equal to object 0 (of another image) and one at 45 degrees to object 1.
    memory = _unit(torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 1.0, 0.0]]))
    parts = matching_loss(a, b, memory=memory)
    s = 1 / math.sqrt(2)
    # rows [a0, a1, b0, b1]: hardest 1, s, 1, s against the 0.2 margin
    assert float(parts["negative"]) == pytest.approx((2 * 0.8 + 2 * (s - 0.2)) / 4, abs=1e-6)
    assert float(parts["positive"]) == pytest.approx(0.0, abs=1e-7)
    # Memory rows of the same image as a row are no negatives of it: object 0's copy is excluded for its rows.
    excluded = torch.tensor([[True, False], [False, False], [True, False], [False, False]])
    parts = matching_loss(a, b, memory=memory, memory_excluded=excluded)
    assert float(parts["negative"]) == pytest.approx((2 * 0.0 + 2 * (s - 0.2)) / 4, abs=1e-6)
    # The memory carries no gradient: only the batch descriptors move.
    grad_memory = memory.clone().requires_grad_(True)
    a_param = a.clone().requires_grad_(True)
    matching_loss(a_param, b, memory=grad_memory)["negative"].backward()
    assert grad_memory.grad is None and a_param.grad is not None and float(a_param.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="memory has shape"):
        matching_loss(a, b, memory=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="memory_excluded"):
        matching_loss(a, b, memory=memory, memory_excluded=torch.zeros(2, 2, dtype=torch.bool))


def test_negative_temperature_weights_the_near_hardest_negatives_and_zero_is_the_paper():
    # Object 0's negatives: object 1 at cosine 0.6 (the hardest) and object 2 at 0.55 (near-hardest); 3 is far.
    a = F.normalize(torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.6, 0.8, 0.0, 0.0], [0.55, 0.0, 0.835, 0.0],
                                  [0.0, 0.0, 0.0, 1.0]]), dim=-1)
    paper = matching_loss(a, a.clone())
    assert float(matching_loss(a, a.clone(), negative_temperature=0.0)["negative"]) == float(paper["negative"])
    # tau -> 0 is the hardest negative; tau > 0 never exceeds it, as each row's weights sum to 1.
    assert float(matching_loss(a, a.clone(), negative_temperature=1e-4)["negative"]) == pytest.approx(
        float(paper["negative"]), abs=1e-6)
    soft = matching_loss(a, a.clone(), negative_temperature=0.05)
    assert 0.0 < float(soft["negative"]) < float(paper["negative"])
    assert float(soft["hardest_negative_score"]) == pytest.approx(float(paper["hardest_negative_score"]))
    with pytest.raises(ValueError, match="negative_temperature"):
        matching_loss(a, a.clone(), negative_temperature=-0.1)
    assert float(aircode_loss(a, a.clone(), torch.rand(8, 3, 6), torch.ones(8, 3, dtype=torch.bool),
                              negative_temperature=0.05)["negative"]) == pytest.approx(float(soft["negative"]))


def test_negative_temperature_reaches_memory_negatives():
    a = F.normalize(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), dim=-1)
    memory = F.normalize(torch.tensor([[0.9, 0.0, 0.436], [0.85, 0.0, -0.527]]), dim=-1)
    plain = matching_loss(a, a.clone(), memory=memory)
    soft = matching_loss(a, a.clone(), memory=memory, negative_temperature=0.05)
    # Row a_0's negatives at 0.9 and 0.85 are both memory rows: the soft term weighs both, below the hardest.
    assert 0.0 < float(soft["negative"]) < float(plain["negative"])
    # The gradient on a_0: the paper's term pushes it from its hardest negative only (along memory row 0);
    # the soft term from the near-hardest one too (a component along memory row 1 apart from row 0).
    apart = F.normalize(memory[1] - (memory[1] @ memory[0]) * memory[0], dim=0)
    along = {}
    for tau in (0.0, 0.05):
        x = a.clone().requires_grad_(True)
        matching_loss(x, a.clone(), memory=memory, negative_temperature=tau)["negative"].backward()
        along[tau] = float(x.grad[0] @ apart)
    assert along[0.0] == pytest.approx(0.0, abs=1e-7)
    assert along[0.05] > 1e-3
    excluded = torch.ones(4, 2, dtype=torch.bool)
    assert float(matching_loss(a, a.clone(), memory=memory, memory_excluded=excluded,
                               negative_temperature=0.05)["negative"]) == pytest.approx(0.0, abs=1e-7)
