"""Training the detector's heads: a run fine-tuned with ``--init`` starts at the given weights."""

from __future__ import annotations

import pytest
import torch

from flowverify.cli import main
from flowverify.detect.api import Detector
from flowverify.detect.training.cache import run_caches
from flowverify.detect.training.loop import DetectTrainConfig, initial_weights, train
from flowverify.errors import InputError
from flowverify.io import load_checkpoint

from conftest import shared_data_dir


def test_initial_weights_are_the_shipped_heads():
    for name in ("detector-s1", "detector-s2"):
        shipped = Detector.from_pretrained(name).head.state_dict()
        state = initial_weights(name)
        assert state.keys() == shipped.keys()
        assert all(torch.equal(state[k], shipped[k]) for k in state)
    # the default's heads are detector-s2's (detector-s3 adds the refiner), not detector-s1's
    default = Detector.from_pretrained().head.state_dict()
    assert all(torch.equal(default[k], v) for k, v in initial_weights("detector-s2").items())
    assert not all(torch.equal(default[k], v) for k, v in initial_weights("detector-s1").items())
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
