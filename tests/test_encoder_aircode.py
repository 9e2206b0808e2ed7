"""AirCode model: shapes, bad input, order invariance, padding equivalence, robustness to one key-point."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

import aircode_server.encoder.aircode as aircode_module
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.weights import default_weights_path, load_weights

COCO = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "coco128" / "images" / "train2017"
SMALL = {"descriptor_dim": 32, "head_dim": 64, "output_dim": 256}


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _sets(sizes, dim, seed=0):
    gen = torch.Generator().manual_seed(seed)
    out = []
    for n in sizes:
        desc = F.normalize(torch.rand(n, dim, generator=gen), dim=-1)
        pos = torch.rand(n, 2, generator=gen) * 2 - 1
        out.append((pos, desc))
    return out


def test_default_conf_shapes_and_unit_norm():
    torch.manual_seed(0)
    model = AirCode().eval()
    assert model.node_dim == 128 + 16
    batch = AirCode.pad(_sets([7, 30], 128))
    with torch.inference_mode():
        out = model(batch)
    assert out["descriptor"].shape == (2, 2048)
    assert out["location"].shape == (2, 30, 2048)
    torch.testing.assert_close(out["descriptor"].norm(dim=-1), torch.ones(2))
    assert torch.all(out["location"][0, 7:] == 0), "location must be zero at padding"
    assert torch.all(out["location"] >= 0), "x^L comes out of a ReLU"
    # About 10 M parameters, as the method describes (fp16 file < 25 MB).
    assert 8e6 < sum(p.numel() for p in model.parameters()) < 12e6


def test_conf_merging_and_unknown_key():
    model = AirCode({"descriptor_dim": 256}, output_dim=512)
    assert model.conf["descriptor_dim"] == 256 and model.conf["output_dim"] == 512
    assert model.conf["num_heads"] == 4
    with pytest.raises(ValueError, match="unknown AirCode conf keys"):
        AirCode(hidden=3)


@pytest.mark.parametrize(
    "descriptors, positions, mask, message",
    [
        ((2, 5, 31), (2, 5, 2), None, r"descriptors has shape \(2, 5, 31\), expected \(2, 5, 32\)"),
        ((5, 32), (5, 2), None, r"descriptors has shape \(5, 32\), expected \(\*, \*, 32\)"),
        ((2, 5, 32), (2, 5, 3), None, r"positions has shape \(2, 5, 3\), expected \(2, 5, 2\)"),
        ((2, 5, 32), (2, 4, 2), None, r"positions has shape \(2, 4, 2\), expected \(2, 5, 2\)"),
        ((2, 5, 32), (2, 5, 2), (2, 6), r"mask has shape \(2, 6\), expected \(2, 5\)"),
    ],
)
def test_bad_shapes_name_actual_and_expected(descriptors, positions, mask, message):
    model = AirCode(SMALL).eval()
    data = {"descriptors": torch.rand(descriptors), "positions": torch.rand(positions)}
    if mask is not None:
        data["mask"] = torch.ones(mask, dtype=torch.bool)
    with pytest.raises(ValueError, match=message):
        model(data)


def test_object_without_keypoints_is_rejected():
    model = AirCode(SMALL).eval()
    batch = AirCode.pad(_sets([4, 6], 32))
    batch["mask"][1] = False
    with pytest.raises(ValueError, match=r"objects \[1\] have no key-points"):
        model(batch)


def test_descriptor_is_invariant_to_keypoint_order():
    torch.manual_seed(1)
    model = AirCode().eval()
    (pos, desc), = _sets([60], 128, seed=3)
    perm = torch.randperm(60, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        a = model(AirCode.pad([(pos, desc)]))
        b = model(AirCode.pad([(pos[perm], desc[perm])]))
        fewer = model(AirCode.pad([(pos[:30], desc[:30])]))["descriptor"]
    assert (a["descriptor"] - b["descriptor"]).abs().max() < 1e-6
    # Per-key-point features depend on the whole graph through attention, yet must follow the
    # permutation exactly (equivariance); this is the strong form of the property.
    assert (a["location"][0, perm] - b["location"][0]).abs().max() < 1e-5
    # Not vacuous: a random init is nearly collapsed, but a different set still moves D far more.
    assert (a["descriptor"] - fewer).abs().max() > 1e-3


@pytest.mark.parametrize("ragged", [True, False], ids=["ragged-attention", "padded-attention"])
def test_batched_equals_one_by_one_in_eval_mode(ragged):
    torch.manual_seed(2)
    model = AirCode().eval()
    model.ragged_attention = ragged
    # Put non-trivial running statistics into the BatchNorms so eval mode is really exercised.
    model.train()
    with torch.no_grad():
        model(AirCode.pad(_sets([40, 25], 128, seed=9)))
    model.eval()
    sets = _sets([5, 37, 120, 64], 128, seed=7)
    with torch.inference_mode():
        batched = model(AirCode.pad(sets))
        for i, s in enumerate(sets):
            single = model(AirCode.pad([s]))
            n = s[0].shape[0]
            assert (batched["descriptor"][i] - single["descriptor"][0]).abs().max() < 1e-4
            assert (batched["location"][i, :n] - single["location"][0]).abs().max() < 1e-4


@pytest.mark.parametrize("ragged", [True, False], ids=["ragged-attention", "padded-attention"])
def test_padding_does_not_enter_training_batchnorm(ragged):
    """In train mode extra padding with garbage values changes neither outputs nor BN running stats."""
    torch.manual_seed(3)
    sets = _sets([9, 14], 32, seed=11)
    model_a = AirCode(SMALL).train()
    model_b = AirCode(SMALL).train()
    model_b.load_state_dict(model_a.state_dict())
    model_a.ragged_attention = model_b.ragged_attention = ragged
    tight = AirCode.pad(sets)
    loose = {k: v.clone() for k, v in tight.items()}
    extra = 20
    loose["descriptors"] = torch.cat([loose["descriptors"], torch.rand(2, extra, 32) * 50], dim=1)
    loose["positions"] = torch.cat([loose["positions"], torch.rand(2, extra, 2) * 50], dim=1)
    loose["mask"] = torch.cat([loose["mask"], torch.zeros(2, extra, dtype=torch.bool)], dim=1)
    out_a = model_a(tight)
    out_b = model_b(loose)
    assert (out_a["descriptor"] - out_b["descriptor"]).abs().max() < 1e-5
    for (name, buf_a), (_, buf_b) in zip(model_a.named_buffers(), model_b.named_buffers()):
        assert torch.allclose(buf_a, buf_b, atol=1e-5), name
    # Gradients flow to every parameter (the losses train through both descriptor and location).
    (out_b["descriptor"].sum() + out_b["location"].mean()).backward()
    missing = [n for n, p in model_b.named_parameters() if p.grad is None]
    assert not missing


def test_ragged_and_padded_attention_agree_with_gradients():
    torch.manual_seed(4)
    model = AirCode(SMALL).train()
    batch = AirCode.pad(_sets([3, 17, 8], 32, seed=12))
    results = []
    for ragged in (True, False):
        model.ragged_attention = ragged
        model.zero_grad()
        out = model(batch)
        (out["descriptor"][:, :5].sum() + out["location"].square().mean()).backward()
        results.append((out["descriptor"].detach(), model.layers[0].qkv.weight.grad.clone()))
    assert (results[0][0] - results[1][0]).abs().max() < 1e-5
    assert (results[0][1] - results[1][1]).abs().max() < 1e-5 * max(1.0, results[1][1].abs().max().item())


def test_pad_checks_shapes():
    with pytest.raises(ValueError, match=r"descriptors\[1\] has shape \(4, 16\), expected \(4, 32\)"):
        AirCode.pad([(torch.zeros(3, 2), torch.zeros(3, 32)), (torch.zeros(4, 2), torch.zeros(4, 16))])
    with pytest.raises(ValueError, match="at least one"):
        AirCode.pad([])


def _real_object_sets(count: int, n: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(positions, RootSIFT descriptors) of n key-points in a quadrant of real COCO frames."""
    import cv2
    import numpy as np

    from aircode_server.encoder.keypoints import build_keypoint_extractor
    from aircode_server.encoder.regions import keypoints_in_region, normalize_positions, prepare_regions

    images = sorted(COCO.glob("*.jpg"))
    if not images:
        pytest.skip(f"no dataset images in {COCO}")
    extractor = build_keypoint_extractor("sift")
    out = []
    for path in images:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        h, w = gray.shape
        features = extractor(gray)
        (spec,) = prepare_regions([{"bbox": [0, 0, w / 2, h / 2]}], h, w)
        inside = keypoints_in_region(features["keypoints"], spec)
        if inside.size < n:
            continue
        inside = np.random.default_rng(len(out)).permutation(inside)[:n]
        pos = normalize_positions(features["keypoints"][inside], spec.bbox)
        out.append((torch.from_numpy(pos), torch.from_numpy(features["descriptors"][inside])))
        if len(out) == count:
            return out
    pytest.skip(f"fewer than {count} images with {n} key-points in a quadrant")


def _one_more_keypoint_cosines(model: AirCode) -> list[float]:
    cosines = []
    with torch.inference_mode():
        for pos, desc in _real_object_sets(count=5, n=101):
            base = model(AirCode.pad([(pos[:100], desc[:100])]))["descriptor"][0]
            more = model(AirCode.pad([(pos, desc)]))["descriptor"][0]
            cosines.append(float(base @ more))
    return cosines


def test_adding_one_keypoint_changes_trained_descriptor_little():
    path = default_weights_path("sift")
    if not path.is_file():
        pytest.skip(f"no shipped trained weights at {path} yet (the training step writes them)")
    model, info = load_weights(path, keypoints="sift")
    assert info.trained, f"{path} is marked untrained ({info.id})"
    cosines = _one_more_keypoint_cosines(model)
    assert min(cosines) > 0.9, cosines


def _model_with_bn_statistics(conf=None, seed=2):
    """An eval-mode model whose BatchNorms hold non-trivial running statistics and affine params."""
    torch.manual_seed(seed)
    model = AirCode(conf or {}).train()
    with torch.no_grad():
        model(AirCode.pad(_sets([40, 25], model.descriptor_dim, seed=9)))
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    return model.eval()


@pytest.mark.parametrize("sizes", [[5, 37, 120, 64], [50, 50, 50], [1], [33]], ids=["mixed", "equal", "one-kp", "one-obj"])
def test_fused_inference_copy_equals_eval_model(sizes):
    model = _model_with_bn_statistics()
    state_before = {k: v.clone() for k, v in model.state_dict().items()}
    fused = model.optimize_for_inference("fp32")
    batch = AirCode.pad(_sets(sizes, 128, seed=7))
    with torch.inference_mode():
        reference = model(batch)["descriptor"]
        out = fused(batch)["descriptor"]
        mask = batch["mask"]
        packed = fused.encode_packed(batch["positions"][mask], batch["descriptors"][mask], mask.sum(1).tolist())
        output = fused.encode_packed(batch["positions"][mask], batch["descriptors"][mask], mask.sum(1).tolist(), key="output")
        reference_output = model(batch)["output"]
    assert (out - reference).abs().max() < 1e-5
    assert torch.equal(out, packed)
    # "output" is W_o's output before the power and the normalisation, as AirCode.forward's (whiten fits it).
    assert (output - reference_output).abs().max() < 1e-4 * reference_output.abs().max()
    # Building the copy must not touch the model the trainer keeps training.
    assert model.state_dict().keys() == state_before.keys()
    for key, value in model.state_dict().items():
        assert torch.equal(value, state_before[key]), key


def _plain_and_powered(key: str, seed: int):
    """A model with BN statistics and a copy of its tensors with conf ``key`` (a power) 0.5."""
    torch.manual_seed(seed)
    plain = _model_with_bn_statistics()
    powered = AirCode({**dict(plain.conf), key: 0.5}).eval()
    powered.load_state_dict(plain.state_dict())
    assert key not in plain.conf and powered.conf[key] == 0.5  # 1 stays out of conf
    return plain, powered


def _check_power_gradients_and_range(key: str, zero_outputs: bool = False) -> None:
    """Finite gradients under conf ``key`` 0.5 (also where the powered value is 0), and a
    ValueError for powers outside (0, 1]."""
    train = AirCode({**SMALL, key: 0.5})
    if zero_outputs:
        with torch.no_grad():
            train.output.weight[:3].zero_()
            train.output.bias[:3].zero_()
    train(AirCode.pad(_sets([3, 9], 32)))["descriptor"].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in train.parameters() if p.grad is not None)
    for bad in (0.0, 1.5, -0.5):
        with pytest.raises(ValueError, match=f"{key} must lie in"):
            AirCode(SMALL, **{key: bad})


def test_pool_power_normalises_the_pooled_sum_before_the_output_layer():
    plain, powered = _plain_and_powered("pool_power", seed=3)
    batch = AirCode.pad(_sets([5, 40, 17], 128, seed=2))
    captured = {}
    hook = plain.output.register_forward_hook(lambda module, args, out: captured.setdefault("pooled", args[0]))
    with torch.inference_mode():
        reference = plain(batch)
        hook.remove()
        out = powered(batch)
        expected = F.normalize(plain.output(captured["pooled"].clamp_min(0).add(1e-6).sqrt() - 1e-3), dim=-1)
        fused = powered.optimize_for_inference("fp32")(batch)["descriptor"]
    assert captured["pooled"].min() >= 0  # sums of ReLU products: the power is defined everywhere
    torch.testing.assert_close(out["descriptor"], expected, atol=1e-5, rtol=1e-4)
    assert (out["descriptor"] - reference["descriptor"]).abs().max() > 1e-2  # it changes the descriptor
    assert (fused - out["descriptor"]).abs().max() < 1e-5  # the served copy applies it too
    _check_power_gradients_and_range("pool_power")  # pooled sums of ReLU products are often 0


def test_output_power_takes_the_signed_power_of_the_output_before_normalisation():
    plain, powered = _plain_and_powered("output_power", seed=5)
    batch = AirCode.pad(_sets([5, 40, 17], 128, seed=6))
    with torch.inference_mode():
        reference = plain(batch)
        out = powered(batch)
        y = reference["output"]
        expected = F.normalize(y.sign() * ((y.abs() + 1e-6).sqrt() - 1e-3), dim=-1)
        fused = powered.optimize_for_inference("fp32")(batch)["descriptor"]
    assert (y < 0).any() and (y > 0).any()  # a signed power: both signs occur and keep their sign
    torch.testing.assert_close(out["output"], y)  # "output" stays the value before the power (whiten fits it)
    torch.testing.assert_close(out["descriptor"], expected, atol=1e-5, rtol=1e-4)
    assert torch.equal(torch.sign(out["descriptor"]), torch.sign(reference["descriptor"]))
    assert (out["descriptor"] - reference["descriptor"]).abs().max() > 1e-2  # it changes the descriptor
    assert (fused - out["descriptor"]).abs().max() < 1e-5  # the served copy applies it too
    _check_power_gradients_and_range("output_power", zero_outputs=True)  # output entries exactly 0


def test_centre_weights_favour_the_box_centre_and_keep_each_sets_total():
    from aircode_server.encoder.aircode import centre_weights

    positions = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.5, -0.5], [0.5, -0.5]])
    owner, counts = torch.tensor([0, 0, 0, 1, 1]), torch.tensor([3, 2])
    weights = centre_weights(positions, owner, counts, 1.0)
    raw = torch.exp(-torch.tensor([0.0, 1.0, 2.0]) / 2)  # exp(-|p|^2 / (2 sigma^2)), sigma 1
    torch.testing.assert_close(weights[:3], 3 * raw / raw.sum())  # each set sums to its count
    assert weights[0] > weights[1] > weights[2]  # the farther from the centre, the less
    torch.testing.assert_close(weights[3:], torch.ones(2))  # one place: the plain sum


def test_centre_sigma_weights_the_pooled_sum_in_training_and_served_maths_alike():
    # The shipped file: its key-points' products differ (a random model's are nearly equal, so
    # any weighting of them sums to about the same).
    shipped = load_weights(default_weights_path("sift"))[0]
    plain, weighted = (AirCode({**dict(shipped.conf), "centre_sigma": sigma}).eval() for sigma in (0.0, 0.8))
    plain.load_state_dict(shipped.state_dict())
    weighted.load_state_dict(shipped.state_dict())
    assert "centre_sigma" not in plain.conf and weighted.conf["centre_sigma"] == 0.8  # 0 stays out of conf
    batch = AirCode.pad(_sets([5, 40, 17], 128, seed=9))
    pooled = []
    hooks = [m.output.register_forward_hook(lambda module, args, out: pooled.append(args[0])) for m in (plain, weighted)]
    with torch.inference_mode():
        reference = plain(batch)["descriptor"]
        out = weighted(batch)["descriptor"]
        for hook in hooks:
            hook.remove()
        fused = weighted.optimize_for_inference("fp32")(batch)["descriptor"]
        plain_fused = plain.optimize_for_inference("fp32")(batch)["descriptor"]
        # Every key-point of a set at one place: equal weights, the plain sum.
        same = dict(batch, positions=torch.full_like(batch["positions"], 0.4))
        torch.testing.assert_close(weighted(same)["descriptor"], plain(same)["descriptor"])
    change = (pooled[1] - pooled[0]).norm(dim=-1) / pooled[0].norm(dim=-1)
    assert (change > 0.01).all()  # it changes every set's pooled sum
    assert (out - reference).abs().max() > 1e-3  # and so the descriptor
    assert (fused - out).abs().max() < 1e-5  # the served copy weights as training does
    assert (plain_fused - reference).abs().max() < 1e-5
    train = AirCode({**SMALL, "centre_sigma": 0.5})
    train(AirCode.pad(_sets([3, 9], 32)))["descriptor"].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in train.parameters() if p.grad is not None)
    for bad in (0.1, -1.0, float("inf")):
        with pytest.raises(ValueError, match="centre_sigma must be 0"):
            AirCode(SMALL, centre_sigma=bad)


def _shipped_with(key: str, values: tuple) -> list[AirCode]:
    """The shipped file's tensors under each value of one conf key. The shipped file, not a random
    model: a random model's attention is near uniform and its descriptors nearly parallel."""
    shipped = load_weights(default_weights_path("sift"))[0]
    models = [AirCode({**dict(shipped.conf), key: value}).eval() for value in values]
    for model in models:
        model.load_state_dict(shipped.state_dict())
    return models


def _local_attention_descriptors(model: AirCode, batch: dict, reference: torch.Tensor) -> torch.Tensor:
    """``model``'s descriptors of ``batch``, checked: ragged and padded attention agree, the served
    copy computes what training does, and they differ from the paper's attention (``reference``)."""
    with torch.inference_mode():
        out = {}
        for ragged in (True, False):
            model.ragged_attention = ragged
            out[ragged] = model(batch)["descriptor"]
        fused = model.optimize_for_inference("fp32")(batch)["descriptor"]
    assert (out[True] - reference).abs().max() > 1e-4  # it changes the descriptors
    torch.testing.assert_close(out[True], out[False])
    torch.testing.assert_close(fused, out[True], atol=1e-5, rtol=1e-4)
    return out[True]


def test_attention_radius_keeps_each_key_points_messages_to_its_neighbours():
    from aircode_server.encoder.aircode import attention_neighbours

    points = torch.tensor([[0.0, 0.0], [0.3, 0.0], [1.0, 1.0]])
    torch.testing.assert_close(attention_neighbours(points, 0.5),
                               torch.tensor([[True, True, False], [True, True, False], [False, False, True]]))
    plain, local, wide = _shipped_with("attention_radius", (0.0, 0.5, 3.0))
    assert "attention_radius" not in plain.conf and local.conf["attention_radius"] == 0.5  # 0 stays out of conf
    sets = _sets([6, 40, 17], 128, seed=5)
    batch = AirCode.pad(sets)
    with torch.inference_mode():
        reference = plain(batch)["descriptor"]
        # Every key-point within 3 of every other ([-1, 1]^2 is 2.83 across): the paper's attention.
        torch.testing.assert_close(wide(batch)["descriptor"], reference)
    out = _local_attention_descriptors(local, batch, reference)
    with torch.inference_mode():
        one_by_one = torch.cat([local(AirCode.pad([s]))["descriptor"] for s in sets])
        # Four key-points at the corners, none within 0.5 of another: each hears only itself.
        far = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [1.0, -1.0]])
        alone = AirCode.pad([(far, sets[0][1][:4])])
        assert (local(alone)["descriptor"] - plain(alone)["descriptor"]).abs().max() > 1e-4
    torch.testing.assert_close(one_by_one, out)  # padding never leaks into a set
    train = AirCode({**SMALL, "attention_radius": 0.5})
    train(AirCode.pad(_sets([3, 9], 32)))["descriptor"].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in train.parameters() if p.grad is not None)
    for bad in (-0.5, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="attention_radius must be 0"):
            AirCode(SMALL, attention_radius=bad)


def test_attention_k_keeps_each_key_points_messages_to_its_nearest():
    from aircode_server.encoder.aircode import attention_neighbours

    points = torch.tensor([[0.0, 0.0], [0.3, 0.0], [1.0, 1.0], [0.35, 0.1]])
    near = attention_neighbours(points, 0.0, 2)
    assert near.sum(dim=1).tolist() == [2, 2, 2, 2] and near.diagonal().all()
    assert near[0].tolist() == [True, True, False, False] and near[2].tolist() == [False, False, True, True]
    assert attention_neighbours(points, 0.5, 3)[2].tolist() == [False, False, True, False]  # both limits hold
    plain, nearest, every = _shipped_with("attention_k", (0, 8, 40))
    assert "attention_k" not in plain.conf and nearest.attention_k == 8
    batch = AirCode.pad(_sets([6, 40, 17], 128, seed=6))
    with torch.inference_mode():
        reference = plain(batch)["descriptor"]
        torch.testing.assert_close(every(batch)["descriptor"], reference)  # k >= every set's size: all of them
    _local_attention_descriptors(nearest, batch, reference)
    for bad in (-1.0, 1.5, float("inf")):
        with pytest.raises(ValueError, match="attention_k must be 0"):
            AirCode(SMALL, attention_k=bad)


def test_fused_copy_folds_batchnorm_not_ignores_it():
    """Changing BN statistics after the snapshot changes the model but not the copy."""
    model = _model_with_bn_statistics()
    fused = model.optimize_for_inference()
    batch = AirCode.pad(_sets([30, 12], 128, seed=4))
    with torch.inference_mode():
        before = fused(batch)["descriptor"]
        model.layers[0].update[1].running_mean.add_(3.0)
        changed = model(batch)["descriptor"]
        refused = model.optimize_for_inference()(batch)["descriptor"]
    assert (changed - before).abs().max() > 1e-4, "the BN statistics must matter to this test"
    assert (refused - changed).abs().max() < 1e-5
    assert torch.equal(fused(batch)["descriptor"], before)


@pytest.mark.parametrize("precision", ["bf16", "int8"])
def test_low_precision_copy_stays_close_to_float32(precision):
    model = _model_with_bn_statistics(seed=6)
    sets = _sets([200, 150, 90, 200, 60], 128, seed=13)
    with torch.inference_mode():
        reference = model(AirCode.pad(sets))["descriptor"]
        out = model.optimize_for_inference(precision)(AirCode.pad(sets))["descriptor"]
    assert out.dtype == torch.float32 and out.shape == reference.shape
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(5))
    assert (out * reference).sum(-1).min() > 0.99
    # Random-init descriptors are nearly parallel, so the cosine alone is lenient: the pairwise
    # similarities (what ranking uses) must also move far less than their spread.
    off_diagonal = ~torch.eye(len(sets), dtype=torch.bool)
    similarity, expected = (out @ out.T)[off_diagonal], (reference @ reference.T)[off_diagonal]
    spread = expected.max() - expected.min()
    assert spread > 1e-3, "objects must differ for this check to mean anything"
    assert (similarity - expected).abs().max() < 0.05 * spread


def test_inference_copy_rejects_bad_input_and_training():
    model = AirCode(SMALL).eval()
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        model.optimize_for_inference("fp16")
    fused = model.optimize_for_inference()
    with pytest.raises(ValueError, match=r"descriptors has shape \(9, 31\), expected \(9, 32\)"):
        fused.encode_packed(torch.zeros(9, 2), torch.zeros(9, 31), [4, 5])
    with pytest.raises(ValueError, match=r"positions has shape \(9, 2\), expected \(8, 2\)"):
        fused.encode_packed(torch.zeros(9, 2), torch.zeros(9, 32), [4, 4])
    with pytest.raises(ValueError, match=r"objects \[1\] have no key-points"):
        fused.encode_packed(torch.zeros(4, 2), torch.zeros(4, 32), [4, 0])
    with pytest.raises(ValueError, match="key must be 'descriptor' or 'output'"):
        fused.encode_packed(torch.zeros(4, 2), torch.zeros(4, 32), [4], key="location")
    with pytest.raises(RuntimeError, match="inference-only"):
        fused.train()
    assert not any(p.requires_grad for p in fused.parameters())


def test_pipeline_serves_the_fused_copy_and_follows_model_changes():
    import numpy as np

    from aircode_server.encoder.pipeline import EncoderPipeline

    pipeline = EncoderPipeline(allow_untrained=True)
    assert pipeline.precision == "fp32"
    sets = [(p.numpy(), d.numpy()) for p, d in _sets([7, 50, 50], 128, seed=21)]
    encoded = pipeline.encode_sets(sets)
    with torch.inference_mode():
        reference = pipeline.model(AirCode.pad([(torch.from_numpy(p), torch.from_numpy(d)) for p, d in sets]))
    assert np.abs(encoded - reference["descriptor"].numpy()).max() < 1e-5
    # In-place weight changes (load_state_dict, a training step) and swapped models are never
    # served from a stale inference snapshot.
    with torch.no_grad():
        pipeline.model.output.bias.add_(1.0)
    assert np.abs(pipeline.encode_sets(sets) - encoded).max() > 1e-3
    torch.manual_seed(8)
    pipeline.model = AirCode().eval()
    with torch.inference_mode():
        swapped = pipeline.model(AirCode.pad([(torch.from_numpy(p), torch.from_numpy(d)) for p, d in sets]))
    assert np.abs(pipeline.encode_sets(sets) - swapped["descriptor"].numpy()).max() < 1e-5
    with pytest.raises(ValueError, match="unknown precision 'fp8'"):
        EncoderPipeline(allow_untrained=True, precision="fp8")
    bf16 = EncoderPipeline(allow_untrained=True, precision="bf16")
    assert bf16.inference_model.precision == "bf16"
    assert (bf16.encode_sets(sets) * encoded).sum(-1).min() > 0.99


@pytest.mark.parametrize("native", [True, False])
def test_precision_auto_follows_the_cpu_and_a_forced_emulated_bf16_warns(native, monkeypatch, caplog):
    monkeypatch.setattr(aircode_module, "native_bf16", lambda: native)
    with caplog.at_level("WARNING", logger="aircode_server"):
        assert aircode_module.resolve_precision("auto") == ("bf16" if native else "fp32")
        assert aircode_module.resolve_precision("fp32") == "fp32"
        assert not caplog.records
        assert aircode_module.resolve_precision("bf16") == "bf16"  # what the user asked for, kept
    warned = [r.getMessage() for r in caplog.records]
    assert (warned == []) if native else ("without native bfloat16" in warned[0] and "'auto' picks fp32" in warned[0])
