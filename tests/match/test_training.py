"""FlowMatchNet training: an interrupted run resumes to the weights of an uninterrupted one;
context blocks added to trained weights start as the identity; a wrong ``--init`` is refused."""

import json
from importlib import resources

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from flowverify.match.api import WEIGHTS  # noqa: E402
from flowverify.match.training.loop import TrainConfig, build_model, train  # noqa: E402

SHIPPED = str(resources.files("flowverify.match") / "weights" / WEIGHTS["flowmatchnet-s1"])


class Pairs:
    """Pairs that are a pure function of the index (like the real sources); ``stop_at`` makes
    the run die there, as a killed job would."""

    def __init__(self, stop_at: int | None = None):
        self.stop_at = stop_at

    def sample(self, i: int) -> dict:
        if i == self.stop_at:
            raise KeyboardInterrupt
        rng = np.random.default_rng(i)
        img = rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)
        shift = rng.uniform(-8, 8, 2).astype(np.float32)
        ys, xs = np.mgrid[0:256, 0:256].astype(np.float32) + 0.5
        return {
            "template": img,
            "mask": np.ones((256, 256), np.uint8),
            "crop": np.roll(img, (int(shift[1]), int(shift[0])), (0, 1)),
            "flow": np.stack([xs + int(shift[0]), ys + int(shift[1])], -1),
            "valid": np.ones((256, 256), bool),
        }


def _config(**kw):
    base = dict(steps=3, batch=1, lr=1e-4, warmup=1, threads=1, val_pairs=1, val_every=2)
    return TrainConfig(**{**base, "ckpt_every": 1, "log_every": 1, **kw})


@pytest.mark.slow
def test_interrupted_run_resumes_to_the_same_weights(tmp_path):
    config = _config()
    train(config, tmp_path / "whole", Pairs(), Pairs())
    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path / "cut", Pairs(stop_at=2), Pairs())  # dies in its third step
    assert torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["step"] == 2
    train(config, tmp_path / "paused", Pairs(), Pairs(), stop_after=1)  # a planned pause
    assert torch.load(tmp_path / "paused" / "last.pt", weights_only=True)["step"] == 1
    train(config, tmp_path / "cut", Pairs(), Pairs())
    train(config, tmp_path / "paused", Pairs(), Pairs())
    a = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)
    for other in ("cut", "paused"):
        b = torch.load(tmp_path / other / "last.pt", weights_only=True)
        assert a["step"] == b["step"] == 3
        for k, v in a["model"].items():
            assert torch.allclose(v.float(), b["model"][k].float(), atol=1e-6), (other, k)
    steps = [json.loads(line)["step"] for line in open(tmp_path / "whole" / "log.jsonl")]
    assert steps[-1] == 3
    with pytest.raises(ValueError, match="another configuration"):
        train(_config(lr=2e-4), tmp_path / "whole", Pairs(), Pairs())


def test_context_blocks_start_as_identity():
    shipped = build_model(TrainConfig(init=SHIPPED)).eval()  # (from_pretrained folds batch norms)
    grown = build_model(TrainConfig(context=True, init=SHIPPED)).eval()
    assert sum(p.numel() for p in grown.parameters()) > sum(p.numel() for p in shipped.parameters())
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(1, 3, 256, 256)).astype(np.float32))
    mask = torch.ones(1, 1, 256, 256)
    with torch.inference_mode():
        assert torch.equal(grown(x, mask, x.flip(-1))["flow"], shipped(x, mask, x.flip(-1))["flow"])


def test_init_that_does_not_fit_is_refused(tmp_path):
    state = torch.load(SHIPPED, weights_only=True)
    state["model"] = {k: v for k, v in state["model"].items() if not k.startswith("head16")}
    torch.save(state, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match="head16"):
        build_model(TrainConfig(init=str(tmp_path / "partial.pt")))


def test_a_distilled_student_trains_only_its_lighter_refinement(tmp_path):
    from flowverify.match.api import FlowMatchNet
    from flowverify.match.training.export import export_weights
    from flowverify.match.training.loop import load_teacher

    teacher = load_teacher("flowmatchnet-s2c")
    config = _config(steps=2, context=True, refine="light", distil="flowmatchnet-s2c")
    student = build_model(config)
    light = sum(p.numel() for n, p in student.named_parameters() if n.startswith(("ref8", "ref4")))
    full = sum(p.numel() for n, p in teacher.named_parameters() if n.startswith(("ref8", "ref4")))
    assert light < full / 3
    train(config, tmp_path / "run", Pairs(), Pairs())
    trained = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["model"]
    kept = teacher.state_dict()
    for k, v in trained.items():  # the encoder and the coarse level stay the teacher's
        if not k.startswith(("ref8.", "ref4.")):
            assert torch.equal(v, kept[k]), k
    assert not torch.equal(trained["ref8.proj.weight"], kept["ref8.proj.weight"])  # (trained)
    path = export_weights(tmp_path / "run" / "last.pt", tmp_path / "light.pt")
    net = FlowMatchNet.from_pretrained(str(path), runtime="torch")
    assert net.module.config.refine == "light"
    with pytest.raises(ValueError, match="outside the refinement"):  # no context: not its teacher's
        build_model(TrainConfig(refine="light", distil="flowmatchnet-s2c"))
