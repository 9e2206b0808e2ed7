"""Weights files: round trip, stable id, fp16 size, mismatch and corruption errors."""

from __future__ import annotations

import pytest
import torch

from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.errors import WeightsError
from aircode_server.encoder.weights import FORMAT, as_stored, default_weights_path, load_weights, save_weights, weights_id_for


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _trained_like(descriptor_dim=128):
    """A model with non-default BatchNorm statistics, as after training."""
    torch.manual_seed(0)
    model = AirCode(descriptor_dim=descriptor_dim).train()
    with torch.no_grad():
        model({"descriptors": torch.rand(2, 30, descriptor_dim), "positions": torch.rand(2, 30, 2) * 2 - 1})
    return model.eval()


def _batch(descriptor_dim=128):
    gen = torch.Generator().manual_seed(1)
    return {
        "descriptors": torch.rand(3, 40, descriptor_dim, generator=gen),
        "positions": torch.rand(3, 40, 2, generator=gen) * 2 - 1,
        "mask": torch.arange(40)[None] < torch.tensor([[40], [12], [25]]),
    }


def test_round_trip_keeps_descriptors_and_id(tmp_path):
    model = _trained_like()
    card = {"steps": 10, "data": "coco128"}
    path = tmp_path / "w.pt"
    weights_id = save_weights(path, model, keypoints="sift", model_card=card, trained=True)
    assert weights_id.startswith("aircode-sift128-") and len(weights_id.split("-")[-1]) == 12
    assert path.stat().st_size < 25e6, "float16 storage keeps the file small"
    loaded, info = load_weights(path, keypoints="sift")
    assert not loaded.training
    assert info.id == weights_id and info.trained and info.model_card == card
    assert info.keypoints == "sift" and info.descriptor_dim == 128
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    with torch.inference_mode():
        a = model(_batch())["descriptor"]
        b = loaded(_batch())["descriptor"]
    assert (a - b).abs().max() < 2e-3  # float16 rounding of the weights
    assert (a * b).sum(-1).min() > 0.9999
    # Same tensors -> same id; saving the loaded model again does not drift.
    assert save_weights(tmp_path / "again.pt", loaded, keypoints="sift", model_card=card, trained=True) == weights_id


def test_as_stored_is_what_the_file_holds(tmp_path):
    model = _trained_like()
    save_weights(tmp_path / "w.pt", model, keypoints="sift", trained=True)
    loaded, _ = load_weights(tmp_path / "w.pt")
    stored = as_stored(model)
    assert not stored.training and stored is not model
    for name, value in loaded.state_dict().items():
        assert torch.equal(stored.state_dict()[name], value), name
    assert not torch.equal(stored.state_dict()["output.weight"], model.state_dict()["output.weight"])  # rounded


def test_id_depends_on_tensors_and_trained_flag(tmp_path):
    model = _trained_like()
    first = save_weights(tmp_path / "a.pt", model, keypoints="sift", trained=True)
    untrained = save_weights(tmp_path / "b.pt", model, keypoints="sift", trained=False)
    assert untrained == first + "-untrained"
    with torch.no_grad():
        model.output.bias[0] += 1.0
    assert save_weights(tmp_path / "c.pt", model, keypoints="sift", trained=True) != first
    _, info = load_weights(tmp_path / "b.pt")
    assert info.trained is False


def test_pool_power_is_part_of_the_file_and_its_id(tmp_path):
    model = _trained_like()
    plain = save_weights(tmp_path / "plain.pt", model, keypoints="sift", trained=True)
    powered_model = AirCode({**dict(model.conf), "pool_power": 0.5})
    powered_model.load_state_dict(model.state_dict())
    powered_model.eval()
    powered = save_weights(tmp_path / "powered.pt", powered_model, keypoints="sift", trained=True)
    assert powered != plain  # the same tensors with another pooling are other descriptors
    assert weights_id_for(powered_model, keypoints="sift", trained=True) == powered
    loaded, info = load_weights(tmp_path / "powered.pt")
    assert info.id == powered and loaded.pool_power == 0.5 and loaded.conf["pool_power"] == 0.5
    with torch.inference_mode():
        assert (loaded(_batch())["descriptor"] * powered_model(_batch())["descriptor"]).sum(-1).min() > 0.9999


def test_output_power_is_part_of_the_file_and_its_id(tmp_path):
    model = _trained_like()
    ids = {}
    for name, conf in {"plain": {}, "pool": {"pool_power": 0.5}, "out": {"output_power": 0.5},
                       "both": {"pool_power": 0.5, "output_power": 0.5}, "out6": {"output_power": 0.6},
                       "centre": {"centre_sigma": 1.0}, "centre0": {"centre_sigma": 0.0}}.items():
        copy = AirCode({**dict(model.conf), **conf})
        copy.load_state_dict(model.state_dict())
        copy.eval()
        ids[name] = save_weights(tmp_path / f"{name}.pt", copy, keypoints="sift", trained=True)
        loaded, info = load_weights(tmp_path / f"{name}.pt")
        assert info.id == ids[name] == weights_id_for(copy, keypoints="sift", trained=True)
        assert loaded.output_power == conf.get("output_power", 1.0) and dict(loaded.conf) == dict(copy.conf)
        assert loaded.centre_sigma == conf.get("centre_sigma", 0.0)
        with torch.inference_mode():
            assert (loaded(_batch())["descriptor"] * copy(_batch())["descriptor"]).sum(-1).min() > 0.9999
    assert ids.pop("centre0") == ids["plain"]  # no centre weight: the plain file, byte for byte in its id
    assert len(set(ids.values())) == len(ids)  # the same tensors under other powers are other weights


def test_backend_mismatch_is_refused(tmp_path):
    path = tmp_path / "sp.pt"
    save_weights(path, AirCode(descriptor_dim=256, head_dim=32, output_dim=64), keypoints="superpoint", trained=True)
    with pytest.raises(WeightsError) as err:
        load_weights(path, keypoints="sift")
    assert (
        "were made for key-points 'superpoint' (N_p=256) but the server is configured for 'sift' (N_p=128)"
        in str(err.value)
    )
    _, info = load_weights(path, keypoints="superpoint")
    assert info.descriptor_dim == 256
    with pytest.raises(WeightsError, match="N_p=128 but the model takes N_p=256"):
        save_weights(tmp_path / "x.pt", AirCode(descriptor_dim=256), keypoints="sift", trained=True)


def test_missing_and_corrupt_files_name_the_path(tmp_path):
    missing = tmp_path / "missing.pt"
    with pytest.raises(WeightsError, match=f"{missing} does not exist"):
        load_weights(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage")
    with pytest.raises(WeightsError, match=f"{junk} could not be read"):
        load_weights(junk)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(WeightsError, match=f"{other} is not an aircode-db weights file"):
        load_weights(other)

    small = AirCode(head_dim=16, output_dim=32)
    good = tmp_path / "good.pt"
    save_weights(good, small, keypoints="sift", trained=True)
    payload = torch.load(good, weights_only=True)
    assert payload["format"] == FORMAT
    payload["state_dict"]["output.bias"] = payload["state_dict"]["output.bias"] + 1
    tampered = tmp_path / "tampered.pt"
    torch.save(payload, tampered)
    with pytest.raises(WeightsError, match=f"{tampered} is corrupt"):
        load_weights(tampered)


def test_default_path_is_inside_the_package():
    path = default_weights_path("sift")
    assert path.name == "aircode_sift.pt" and path.parent.name == "weights"
    assert path.parent.parent.name == "aircode_server"


def test_card_training_option_follows_a_whitened_card_back_to_its_training():
    from aircode_server.encoder.weights import card_training_option

    trained = {"view": {"max_keypoints_per_object": 128}, "deformation": {"probability": 0.5}}
    whitened = {"whitening": {"view": {"max_keypoints_per_object": 128}}, "whitened_from": {"model_card": trained}}
    again = {"whitened_from": {"model_card": whitened}}
    assert card_training_option(trained, "view") == {"max_keypoints_per_object": 128}
    assert card_training_option(again, "view") == {"max_keypoints_per_object": 128}  # two whitenings back
    assert card_training_option(whitened, "deformation") == {"probability": 0.5}
    assert card_training_option({"view": {"a": 1}, "whitened_from": {"model_card": trained}}, "view") == {"a": 1}  # its own first
    assert card_training_option(None, "view") == {} and card_training_option({}, "deformation") == {}
