"""Training the detector's heads: a run fine-tuned with ``--init`` starts at the given weights;
the encoder's last blocks fine-tuned beside them (``--tune-from``) start as the frozen encoder."""

from __future__ import annotations

import pytest
import torch

from flowverify.cli import main
from flowverify.detect.api import Detector, state_digest
from flowverify.detect.features import Encoder, tunable_blocks
from flowverify.detect.training.cache import run_caches
from flowverify.detect.training.export import export_detector
from flowverify.detect.training.loop import DetectTrainConfig, TunedHeads, initial_weights, train
from flowverify.errors import InputError
from flowverify.io import load_checkpoint

from conftest import shared_data_dir


def test_initial_weights_are_the_shipped_heads():
    for name in ("detector-s1", "detector-s2"):
        shipped = Detector.from_pretrained(name).head.state_dict()
        state = initial_weights(name)
        assert state.keys() == shipped.keys()
        assert all(torch.equal(state[k], shipped[k]) for k in state)
    # the default, detector-s3, keeps detector-s2's heads (it adds the refiner), not detector-s1's;
    # detector-s4 fine-tuned them with the encoder's blocks 8-10 and keeps detector-s3's refiner
    default = Detector.from_pretrained(runtime="torch")
    heads = default.head.state_dict()
    assert all(torch.equal(heads[k], v) for k, v in initial_weights("detector-s2").items())
    assert not all(torch.equal(heads[k], v) for k, v in initial_weights("detector-s1").items())
    tuned = Detector.from_pretrained("detector-s4", runtime="torch")
    assert tuned.encoder.tuned["first"] == 8 and default.encoder.tuned is None
    own = tuned.head.state_dict()
    assert not all(torch.equal(own[k], v) for k, v in initial_weights("detector-s2").items())
    own, base = tuned.refiner.state_dict(), default.refiner.state_dict()
    assert all(torch.equal(own[k], base[k]) for k in base)
    with pytest.raises(InputError):
        initial_weights("no-such-detector")


@pytest.mark.slow
def test_a_fine_tuned_run_starts_from_its_init_weights(tmp_path):
    data = shared_data_dir()
    if not (data / "eth80").exists():
        pytest.skip(f"eth80 not found under {data}")
    bench = tmp_path / "eth80-tiny"
    args = ["bench", "generate", "--family", "eth80", "--preset", "tiny", "--out", str(bench)]
    assert main([*args, "--data", str(data), "--splits", "train", "--scenes", "2", "-q"]) == 0
    caches = run_caches(tmp_path / "run", [bench])
    shipped = initial_weights("detector-s1")
    # One step at learning rate 0 leaves the weights where the run started.
    for init, same in (("detector-s1", True), (None, False)):
        run = tmp_path / f"run-{init}"
        config = DetectTrainConfig(steps=1, batch=1, lr=0.0, warmup=1, threads=1, init=init)
        train(config, run, caches)
        model = load_checkpoint(run / "last.pt")["model"]
        assert all(torch.equal(model[k], shipped[k]) for k in shipped) is same
    # with the encoder's blocks 8-10 tuned too: the cache holds block 8's input (80 channels),
    # and a step at learning rate 0 leaves the heads at their init and the blocks ImageNet's
    tuned_caches = run_caches(tmp_path / "run", [bench], first=8)
    assert tuned_caches[0].feats.shape[1] == 80
    config = DetectTrainConfig(
        steps=1, batch=1, lr=0.0, warmup=1, threads=1, init="detector-s1", tune_from=8
    )
    train(config, tmp_path / "run-tuned", tuned_caches)
    model = load_checkpoint(tmp_path / "run-tuned" / "last.pt")["model"]
    assert all(torch.equal(model[f"head.{k}"], shipped[k]) for k in shipped)
    imagenet = tunable_blocks(8).state_dict()
    assert all(torch.equal(model[f"blocks.{k}"], imagenet[k]) for k in imagenet)


def _perturbed(blocks: torch.nn.Module) -> dict:
    return {k: v + 0.01 * torch.ones_like(v) for k, v in blocks.state_dict().items()}


def test_tuned_blocks_start_as_the_frozen_encoder_and_load_into_it():
    torch.manual_seed(0)
    frozen, upto8 = Encoder(), Encoder(blocks=8)
    blocks = tunable_blocks(8)
    rgb = (torch.rand(1, 3, 96, 128) * 255).to(torch.uint8)
    with torch.no_grad():
        tuned = upto8(rgb)
        for block in blocks:
            tuned = block(tuned)
    expected = frozen(rgb)
    assert tuned.shape == expected.shape == (1, 112, 6, 8)
    assert torch.allclose(tuned, expected, atol=1e-4)
    # the blocks' state loads into an encoder; changed, it changes the features, and the
    # graph of the tuned encoder is cached apart from the frozen one's
    assert torch.allclose(
        Encoder(tuned={"first": 8, "model": blocks.state_dict()})(rgb), expected, atol=1e-4
    )
    changed = Encoder(tuned={"first": 8, "model": _perturbed(blocks)})
    assert not torch.allclose(changed(rgb), expected, atol=1e-2)
    assert torch.equal(changed.rest(upto8(rgb)), changed(rgb))
    assert state_digest(_perturbed(blocks)) != state_digest(blocks.state_dict())
    with pytest.raises(InputError):
        Encoder(tuned={"first": 9, "model": blocks.state_dict()})
    with pytest.raises(InputError):
        tunable_blocks(11)


def test_exported_tuned_weights_carry_the_blocks_and_keep_the_base_refiner(tmp_path, monkeypatch):
    model = TunedHeads(8)
    model.head.load_state_dict(initial_weights("detector-s2"))
    blocks = _perturbed(model.blocks)
    model.blocks.load_state_dict(blocks)
    ckpt = tmp_path / "last.pt"
    config = {"tune_from": 8, "batch": 8, "queries": 4, "seed": 0}
    torch.save({"model": model.state_dict(), "config": config, "step": 1, "elapsed": 1.0}, ckpt)
    path, meta = export_detector(ckpt, tmp_path / "tuned.pt", base="detector-s3")
    assert meta["base"] == "detector-s3"
    tuned = Detector.from_pretrained(path, runtime="torch")
    shipped = Detector.from_pretrained("detector-s3", runtime="torch")
    assert tuned.encoder.tuned["first"] == 8
    head, ref = tuned.head.state_dict(), shipped.head.state_dict()
    assert all(torch.equal(head[k], ref[k]) for k in ref)
    own, base = tuned.refiner.state_dict(), shipped.refiner.state_dict()
    assert all(torch.equal(own[k], base[k]) for k in base)
    net = tuned.encoder.net._blocks[8:].state_dict()
    assert all(torch.equal(net[k], blocks[k]) for k in blocks)

    # on ONNX Runtime: the tuned blocks are in the exported graph, cached apart from ImageNet's
    pytest.importorskip("onnxruntime")
    monkeypatch.setenv("FLOWVERIFY_CACHE", str(tmp_path / "graphs"))
    torch.manual_seed(0)
    on_graph = Detector.from_pretrained(path, runtime="onnx").encoder
    frozen = Detector.from_pretrained("detector-s3", runtime="onnx").encoder
    rgb = (torch.rand(1, 3, 96, 128) * 255).to(torch.uint8)
    assert torch.allclose(on_graph(rgb), tuned.encoder(rgb), atol=1e-3)
    assert not torch.allclose(frozen(rgb), tuned.encoder(rgb), atol=1e-2)
    assert len(list((tmp_path / "graphs" / "graphs").iterdir())) == 2
