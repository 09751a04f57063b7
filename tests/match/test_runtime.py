"""The exported graphs on ONNX Runtime and OpenVINO against eager PyTorch: flow, every test's
score and the verdicts; the manifest; the cache; the fallback without the extra."""

import hashlib
import json

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")
skimage_data = pytest.importorskip("skimage.data")

from flowverify.cli import main  # noqa: E402
from flowverify.errors import InputError  # noqa: E402
from flowverify.formats import Detections  # noqa: E402
from flowverify.formats.templates import load_templates  # noqa: E402
from flowverify.geometry import iou_xywh  # noqa: E402
from flowverify.match import runtime  # noqa: E402
from flowverify.match.api import FlowMatchNet  # noqa: E402
from flowverify.verify.config import VerifyConfig  # noqa: E402
from flowverify.verify.objects import load_objects  # noqa: E402
from flowverify.verify.rigidity import GUIDED_POINTS, MAX_POINTS  # noqa: E402
from flowverify.verify.verifier import Verifier  # noqa: E402

from worlds import verify_world  # noqa: E402

PACKAGES = {"onnx": "onnxruntime", "openvino": "openvino"}
COUNTED = ("FRigid", "FPrec")  # scores that count points: one point may cross the line


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One graph cache for the module (each export costs seconds)."""
    with pytest.MonkeyPatch.context() as mp:
        folder = tmp_path_factory.mktemp("graphs")
        mp.setenv("FLOWVERIFY_CACHE", str(folder))
        yield folder


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return verify_world(tmp_path_factory.mktemp("world"))


def _needs(name: str) -> None:
    pytest.importorskip(PACKAGES[name])


@pytest.fixture(scope="module")
def scene_and_verifiers(cache, world):
    """The world's scene, its first four detections, and a score-mode verifier per runtime
    (built when first asked for)."""
    root, dets = world
    objects = load_objects(load_templates(root / "objects.json"), root)
    scene = cv2.cvtColor(cv2.imread(str(root / "scene.png")), cv2.COLOR_BGR2RGB)
    built = {}

    def verifier(name: str) -> Verifier:
        if name not in built:
            built[name] = Verifier(objects, "flowmatchnet", all_scores=True, runtime=name)
        return built[name]

    return scene, Detections.from_records(dets[:4]), verifier


def _close(test: str, x: np.ndarray, y: np.ndarray, points: np.ndarray, drawn: int) -> bool:
    """Continuous scores within 1e-4; counted ones within one point per viewpoint (FRigid of
    its ``drawn`` points, FPrec of all the template's ``points``)."""
    if test in COUNTED:
        tol = 1.0 / (np.minimum(points, drawn) if test == "FRigid" else points) + 1e-6
    else:
        tol = 1e-4
    return bool((np.isnan(x) | (np.abs(x - y) <= tol)).all())


@pytest.mark.parametrize("name", ["onnx", "openvino"])
def test_flow_on_the_runtime_agrees_with_torch(cache, name):
    # a real photo and its rotation, 4 viewpoints, two refined: every level the graphs hold
    _needs(name)
    img = cv2.resize(skimage_data.astronaut(), (256, 256), interpolation=cv2.INTER_AREA)
    mask = np.zeros((256, 256), np.uint8)
    cv2.ellipse(mask, (128, 120), (95, 110), 0, 0, 360, 1, -1)
    crop = cv2.warpAffine(img, cv2.getRotationMatrix2D((128, 128), 12, 0.85), (256, 256))
    views = [
        cv2.warpAffine(img, cv2.getRotationMatrix2D((128, 128), a, 1), (256, 256))
        for a in (0, 8, 16, 24)
    ]
    got = {}
    for r in ("torch", name):
        net = FlowMatchNet.from_pretrained(runtime=r)
        assert net.runtime == r
        got[r] = net.match_prepared([net.prepare_template(v, mask) for v in views], crop, 2)
    assert sorted(m.stride for m in got[name]) == [4, 4, 16, 16]
    for a, b in zip(got["torch"], got[name], strict=True):
        assert a.stride == b.stride
        assert np.abs(a.crop_xy - b.crop_xy).max() < 0.01  # px
        assert np.abs(a.confidence - b.confidence).max() < 1e-4
        assert np.abs(a.head.features - b.head.features).max() < 1e-4


@pytest.mark.parametrize("name", ["onnx", "openvino"])
def test_scores_and_verdicts_on_the_runtime_agree_with_torch(scene_and_verifiers, name):
    # score mode (every test of every viewpoint), with the paper's FRigid and the guided one
    _needs(name)
    scene, dets, verifier = scene_and_verifiers
    assert verifier(name).backend.net.runtime == name and verifier(name).backend.head is not None
    points = {
        c: np.array([len(p.matcher.template_xy) for p in t], float)
        for c, t in verifier("torch").prepared([1, 2]).items()
    }
    for sample, drawn in (("paper", MAX_POINTS), ("guided", GUIDED_POINTS)):
        config = VerifyConfig.from_dict(
            {"checks": {"FRigid": {"sample": sample}}}, VerifyConfig.shipped()
        )
        ref = verifier("torch").variant(config).verify(scene, dets)
        got = verifier(name).variant(config).verify(scene, dets)
        for cat, a, b in zip(dets.category_ids, ref, got, strict=True):
            assert a.passed == b.passed and a.reasons == b.reasons
            assert set(a.scores) == set(b.scores) == set(verifier(name).tests)
            for test in a.scores:
                x, y = np.array(a.scores[test]), np.array(b.scores[test])
                assert x.shape == y.shape and np.isnan(x).tolist() == np.isnan(y).tolist()
                if x.size:  # (none where the box is outside the image)
                    assert _close(test, x, y, points.get(int(cat), 1.0), drawn), (test, x, y)


def test_export_writes_graphs_and_a_manifest_tied_to_the_weights(tmp_path):
    pytest.importorskip("onnxruntime")
    assert main(["export-onnx", "-o", str(tmp_path / "out")]) == 0
    manifest = json.loads((tmp_path / "out" / "flowmatchnet" / "manifest.json").read_text())
    assert manifest["opset"] == 17 and manifest["weights"] == "flowmatchnet-s2c"
    assert set(manifest["graphs"]) == {"template", "crop", "coarse", "refine", "head"}
    assert manifest["graphs"]["crop"]["inputs"] == {"crop": ["B", 3, 256, 256]}
    from flowverify.io import resolve_weights
    from flowverify.match.api import WEIGHTS

    path = resolve_weights("flowmatchnet-s2c", "flowverify.match", WEIGHTS, "FlowMatchNet")
    with open(path, "rb") as f:
        assert (
            manifest["weights_sha256"]["flowmatchnet_s2c.pt"]
            == hashlib.sha256(f.read()).hexdigest()
        )
    for g in manifest["graphs"].values():
        data = (tmp_path / "out" / "flowmatchnet" / g["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == g["sha256"]
    detector = json.loads((tmp_path / "out" / "detector" / "manifest.json").read_text())
    assert detector["graphs"]["encoder"]["inputs"] == {"image": ["B", 3, "H", "W"]}
    # a folder holding other files is refused, in one line, before any work
    (tmp_path / "busy" / "detector").mkdir(parents=True)
    (tmp_path / "busy" / "detector" / "notes.txt").write_text("mine")
    assert main(["export-onnx", "-o", str(tmp_path / "busy")]) == 2
    assert (tmp_path / "busy" / "detector" / "notes.txt").read_text() == "mine"


def test_the_cache_is_keyed_by_the_weights(cache):
    from flowverify.match.onnx_export import cache_key

    pytest.importorskip("onnxruntime")
    FlowMatchNet.from_pretrained(runtime="onnx")
    folders = sorted((cache / "graphs").glob("flowmatchnet-*"))
    assert len(folders) == 1
    stamp = (folders[0] / "manifest.json").stat().st_mtime_ns
    FlowMatchNet.from_pretrained(runtime="onnx")  # reused, not exported again
    assert (folders[0] / "manifest.json").stat().st_mtime_ns == stamp
    hashes = json.loads((folders[0] / "manifest.json").read_text())["weights_sha256"]
    other = {**hashes, "flowmatchnet_s2c.pt": "0" * 64}
    assert cache_key("flowmatchnet", hashes) != cache_key("flowmatchnet", other)
    assert folders[0].name.endswith(cache_key("flowmatchnet", hashes)[:20])


def test_without_the_extra_torch_runs_and_says_so_once(monkeypatch, capsys):
    monkeypatch.setattr(runtime, "available", lambda name: name == "torch")
    runtime._fall_back.cache_clear()
    assert runtime.resolve("openvino") == "torch"
    assert runtime.resolve("openvino") == "torch"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "runtime" in err[0] and "torch" in err[0]
    runtime._fall_back.cache_clear()


@pytest.mark.parametrize(
    "setting, network, expected",
    [
        (None, "flowmatchnet", runtime.DEFAULTS["flowmatchnet"]),  # nothing chosen: the default
        (None, "detector", runtime.DEFAULTS["detector"]),  # the detector's own default
        ("torch", "detector", "torch"),  # the environment's choice, for every network
    ],
)
def test_the_runtime_is_chosen_by_argument_context_or_environment(
    monkeypatch, setting, network, expected
):
    monkeypatch.delenv(runtime.ENV, raising=False)
    if setting:
        monkeypatch.setenv(runtime.ENV, setting)
    if not runtime.available(expected):
        pytest.skip(f"{expected} is not installed")
    assert runtime.resolve(None, network) == expected
    with runtime.chosen("torch"):
        assert runtime.resolve() == "torch"
    monkeypatch.setenv(runtime.ENV, "tpu")
    with pytest.raises(InputError, match="unknown runtime"):
        runtime.resolve()


def test_an_unknown_runtime_is_refused_on_the_command_line(capsys):
    assert (
        main(
            [
                "detect",
                "--objects",
                "o.json",
                "--coco",
                "c.json",
                "--image-root",
                ".",
                "-o",
                "d.json",
                "--runtime",
                "tpu",
            ]
        )
        == 2
    )
    assert "--runtime" in capsys.readouterr().err


def test_the_engines_and_the_service_carry_the_runtime(cache, world):
    # the recipes workers build from (local pool, Ray actors) and the service's settings
    from flowverify.engine.jobs import DetectSpec, VerifySpec
    from flowverify.serve.settings import ServeSettings

    pytest.importorskip("onnxruntime")
    root, _ = world
    spec = VerifySpec(str(root / "objects.json"), "flowmatchnet", runtime="onnx")
    assert spec.build().backend.net.runtime == "onnx"
    detector = DetectSpec(str(root / "objects.json"), threads=1, runtime="onnx").build()
    assert detector.runtime == "onnx" and detector.encoder.graph is not None
    assert ServeSettings.from_dict({"objects": "o.json", "runtime": "onnx"}).runtime == "onnx"
    with pytest.raises(InputError, match="unknown runtime"):
        ServeSettings(objects="o.json", runtime="tpu")


@pytest.mark.parametrize("name", ["onnx", "openvino"])
def test_the_detector_on_the_runtime_finds_what_torch_finds(cache, world, name):
    from flowverify.detect.api import Detector
    from flowverify.engine.jobs import DetectSpec

    _needs(name)
    root, _ = world
    scene = cv2.cvtColor(cv2.imread(str(root / "scene.png")), cv2.COLOR_BGR2RGB)
    objects = load_objects(load_templates(root / "objects.json"), root)

    def detect(runtime, precision):
        detector = Detector.from_pretrained(runtime=runtime, top_k=20, precision=precision)
        detector.enroll(objects)
        return detector.detect(scene)

    # float32: only the encoders' last bits differ, so the boxes agree to a hundredth of a pixel
    a, b = detect("torch", "float32"), detect(name, "float32")
    assert len(a) == len(b) > 0 and (a.category_ids == b.category_ids).all()
    assert np.abs(a.boxes_xywh - b.boxes_xywh).max() < 0.01  # px
    assert np.abs(a.scores - b.scores).max() < 1e-5
    # the default (the engine's recipe): where the CPU multiplies bfloat16 natively the similarity
    # products and the heads' and refiner's layers are bfloat16 (8 bits of mantissa), so a last-bit
    # difference of the features can move a refined box by a few hundredths of its size
    found = {
        r: DetectSpec(str(root / "objects.json"), top_k=20, threads=1, runtime=r)
        .build()
        .detect(scene)
        for r in ("torch", name)
    }
    a, b = found["torch"], found[name]
    assert len(a) == len(b) > 0 and (a.category_ids == b.category_ids).all()
    overlap = [iou_xywh(p, q) for p, q in zip(a.boxes_xywh, b.boxes_xywh, strict=True)]
    assert min(overlap) > 0.95
    assert np.abs(a.scores - b.scores).max() < 1e-3


@pytest.mark.parametrize("name", ["onnx", "openvino"])
def test_the_detector_on_the_runtime_in_float32_finds_what_torch_finds(cache, world, name):
    from flowverify.detect.api import Detector

    _needs(name)
    root, _ = world
    scene = cv2.cvtColor(cv2.imread(str(root / "scene.png")), cv2.COLOR_BGR2RGB)
    objects = load_objects(load_templates(root / "objects.json"), root)
    found = {}
    for r in ("torch", name):
        detector = Detector.from_pretrained(top_k=20, runtime=r, precision="float32")
        detector.enroll(objects)
        found[r] = detector.detect(scene)
    a, b = found["torch"], found[name]
    assert len(a) == len(b) > 0 and (a.category_ids == b.category_ids).all()
    assert np.abs(a.boxes_xywh - b.boxes_xywh).max() < 0.01  # px
    assert np.abs(a.scores - b.scores).max() < 1e-4


def test_an_unwritable_cache_is_one_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    (tmp_path / "file").write_text("not a folder")
    monkeypatch.setenv("FLOWVERIFY_CACHE", str(tmp_path / "file" / "cache"))
    with pytest.raises(InputError, match="FLOWVERIFY_CACHE"):
        FlowMatchNet.from_pretrained(runtime="onnx")
