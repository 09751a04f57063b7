"""Hypothesis strategies for malformed and adversarial input files.

A case is built from a *valid* file of the format (so that the mutation reaches deep into the
reader, past the first type check) by one of:

* structured mutations of the parsed document, 1-3 of them at random paths: delete a key or an
  item, replace a value with any JSON value or with a hostile one (an id of the other type,
  ``10**30``, ``-1``, ``true``, ``""``, ``"yes"``, a string where a number goes, a list, a deeply
  nested list), duplicate an item, add an unknown key; raw tokens that ``json.dumps`` never writes
  (``NaN``, ``Infinity``, ``1e400``, a 5000-digit integer) are spliced into the text;
* byte mutations of the valid text: truncation, a flipped byte, inserted garbage, a BOM;
* a whole file of random JSON, or random bytes.
"""

from __future__ import annotations

import copy
import json

from hypothesis import strategies as st

RAW_TOKENS = ("NaN", "Infinity", "-Infinity", "1e400", "-1e400", "9" * 5000, "-0.0")

HOSTILE = st.one_of(
    st.sampled_from(
        [
            None,
            True,
            False,
            0,
            -1,
            1,
            2**63,
            -(2**63) - 1,
            10**30,
            1.5,
            -0.0,
            1e308,
            "",
            "0",
            "1",
            "2823",
            "yes",
            "false",
            "nan",
            "a/../../b",
            "\u00e9\u0000x",
            [],
            {},
            [[]],
            [1, 2],
        ]
    ),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=12),
)

JSON = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False), st.text()),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=16,
)


def _paths(doc, prefix=(), depth=0, out=None, limit=4000):
    """Every path (tuple of keys / indices) into ``doc``, breadth-limited."""
    out = [] if out is None else out
    if len(out) >= limit or depth > 6:
        return out
    items = (
        doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    )
    for key, value in items:
        out.append((*prefix, key))
        _paths(value, (*prefix, key), depth + 1, out, limit)
    return out


def _parent(doc, path):
    for key in path[:-1]:
        doc = doc[key]
    return doc


def _mutate_once(data, doc, raw: list):
    paths = _paths(doc)
    if not paths:
        return data.draw(JSON, label="whole document")
    path = data.draw(st.sampled_from(paths), label="path")
    parent, key = _parent(doc, path), path[-1]
    op = data.draw(st.sampled_from(["delete", "hostile", "json", "raw", "dup", "extra", "nest"]))
    if op == "delete":
        del parent[key]
    elif op == "hostile":
        # a copy: the strategy's lists and dicts are shared between cases
        parent[key] = copy.deepcopy(data.draw(HOSTILE, label="hostile value"))
    elif op == "json":
        parent[key] = data.draw(JSON, label="json value")
    elif op == "raw":
        raw.append(data.draw(st.sampled_from(RAW_TOKENS), label="raw token"))
        parent[key] = f"\x00RAW{len(raw) - 1}"
    elif op == "dup" and isinstance(parent, list):
        parent.insert(key, copy.deepcopy(parent[key]))
    elif op == "extra" and isinstance(parent, dict):
        parent[data.draw(st.sampled_from(["extra", "ID", "id ", "color"]))] = 1
    elif op == "nest":
        parent[key] = json.loads("[" * 200 + "]" * 200)
    return doc


def _byte_mutation(data, blob: bytes) -> bytes:
    op = data.draw(st.sampled_from(["truncate", "flip", "insert", "bom"]), label="byte op")
    if not blob:
        return data.draw(st.binary(max_size=64))
    at = data.draw(st.integers(0, len(blob) - 1), label="offset")
    if op == "truncate":
        return blob[:at]
    if op == "flip":
        return blob[:at] + bytes([blob[at] ^ data.draw(st.integers(1, 255))]) + blob[at + 1 :]
    if op == "insert":
        return blob[:at] + data.draw(st.binary(min_size=1, max_size=16)) + blob[at:]
    return b"\xef\xbb\xbf" + blob


def malformed_json(data, valid) -> bytes:
    """The bytes of one adversarial variant of the JSON document ``valid`` (see module docs)."""
    kind = data.draw(st.sampled_from(["structured"] * 6 + ["bytes"] * 2 + ["json", "random"]))
    if kind == "random":
        return data.draw(st.binary(max_size=256), label="random bytes")
    if kind == "json":
        return json.dumps(data.draw(JSON, label="random json")).encode()
    text = json.dumps(valid).encode()
    if kind == "bytes":
        return _byte_mutation(data, text)
    doc, raw = copy.deepcopy(valid), []
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        doc = _mutate_once(data, doc, raw)
    text = json.dumps(doc)
    for k, token in enumerate(raw):
        text = text.replace(f'"\\u0000RAW{k}"', token)
    return text.encode()


def malformed_image(data, valid: bytes) -> bytes:
    """One adversarial variant of the encoded image ``valid``: a byte mutation, random bytes, or
    a valid encoding of an odd image (1 x 1, one long row, 16-bit, gray with alpha, palette,
    CMYK, bilevel), as PNG, TIFF or JPEG."""
    import io

    import numpy as np
    from PIL import Image

    kind = data.draw(st.sampled_from(["bytes", "bytes", "random", "odd"]), label="image kind")
    if kind == "random":
        return data.draw(st.binary(max_size=256))
    if kind == "bytes":
        return _byte_mutation(data, valid)
    h, w = data.draw(st.sampled_from([(1, 1), (1, 300), (300, 1), (15, 17), (40, 40)]))
    mode = data.draw(st.sampled_from(["L", "LA", "P", "I;16", "RGBA", "CMYK", "1", "RGB"]))
    fmt = data.draw(st.sampled_from(["PNG", "TIFF", "JPEG"]))
    if fmt == "JPEG" and mode not in ("L", "RGB", "CMYK"):
        fmt = "PNG"
    if fmt == "PNG" and mode == "CMYK":
        fmt = "TIFF"
    pixels = np.random.default_rng(h * w).integers(0, 255, (h, w, 3)).astype(np.uint8)
    img = Image.fromarray(pixels).convert(mode)
    buf = io.BytesIO()
    img.save(buf, format=fmt)
    return buf.getvalue()
