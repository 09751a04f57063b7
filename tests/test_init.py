"""The top-level names: each is its module's object, and ``import flowverify`` stays light."""

import subprocess
import sys
from importlib import import_module

import pytest

import flowverify


def test_import_flowverify_imports_neither_torch_nor_opencv():
    code = (
        "import sys, flowverify; "
        "heavy = [m for m in ('torch', 'cv2') if m in sys.modules]; "
        "assert not heavy, heavy; print(len(flowverify.__all__))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == len(flowverify.__all__) > 0


@pytest.mark.parametrize("name", flowverify.__all__)
def test_every_top_level_name_is_its_modules_object(name):
    value = getattr(flowverify, name)
    assert value is getattr(import_module(flowverify._LAZY[name]), name)
    assert name in dir(flowverify)


def test_from_import_of_the_quickstart_names():
    from flowverify import Detector, Verifier, enroll, load_objects, read_image

    assert Detector.__name__ == "Detector" and Verifier.__name__ == "Verifier"
    assert callable(enroll) and callable(load_objects) and callable(read_image)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        flowverify.Nope  # noqa: B018
    with pytest.raises(ImportError):
        from flowverify import Nope  # noqa: F401
