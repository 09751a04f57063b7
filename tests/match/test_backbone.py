"""The ImageNet weights are loaded right: the classifier recognises two scikit-image photos."""

import cv2
import pytest

torch = pytest.importorskip("torch")
skimage_data = pytest.importorskip("skimage.data")

from flowverify.match.backbone import EfficientNetLite0, normalise  # noqa: E402


def _centre_crop(img, size=224):
    h, w = img.shape[:2]
    s = 256 / min(h, w)
    img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    h, w = img.shape[:2]
    y, x = (h - size) // 2, (w - size) // 2
    return img[y : y + size, x : x + size]


@pytest.mark.parametrize(
    ("photo", "label"), [("chelsea", 285), ("coffee", 967)]
)  # Egyptian cat, espresso
def test_classifier_ranks_the_right_class_first(photo, label):
    net = EfficientNetLite0.pretrained().eval()
    img = _centre_crop(getattr(skimage_data, photo)())
    with torch.inference_mode():
        logits = net(normalise(torch.from_numpy(img).permute(2, 0, 1)[None]))
    assert int(logits.argmax()) == label


def test_truncated_encoder_strides():
    net = EfficientNetLite0.pretrained(num_blocks=11, head=False).eval()
    with torch.inference_mode():
        f4, f8, f16 = net.features(torch.zeros(1, 3, 256, 256), taps=(2, 4))
    assert f4.shape[-1] == 64 and f8.shape[-1] == 32 and f16.shape[-1] == 16


def test_folded_batchnorm_gives_the_same_features_and_classes():
    net = EfficientNetLite0.pretrained().eval()
    folded = EfficientNetLite0.pretrained().fold_batchnorm()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    img = _centre_crop(skimage_data.chelsea())
    x = normalise(torch.from_numpy(img).permute(2, 0, 1)[None])
    with torch.inference_mode():
        for a, b in zip(net.features(x, taps=(2, 4)), folded.features(x, taps=(2, 4)), strict=True):
            assert (a - b).abs().max() <= 1e-4 * a.abs().max()
        assert int(folded(x).argmax()) == 285
        once = folded.features(x)[-1]
    folded.fold_batchnorm()  # folding twice changes nothing
    with torch.inference_mode():
        assert torch.equal(folded.features(x)[-1], once)
