"""Reading a request's body: multipart forms with known fields, their files and texts, strict
JSON, the image of a request (a form's part or the raw body), an enrolment's fields."""

import json

from fastapi import Request

from flowverify.serve.errors import ApiError

RAW_TYPES = ("image/", "application/octet-stream")


def strict_json(text: str, what: str):
    def refuse(name):
        raise ValueError(f"{name} is not valid JSON")

    try:
        return json.loads(text, parse_constant=refuse)
    except (ValueError, RecursionError) as exc:
        raise ApiError(422, "invalid_json", f"{what}: {exc}") from None


async def read_form(request: Request, files: int, fields: set[str], required: set[str]):
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise ApiError(415, "unsupported_media_type", "send multipart/form-data")
    form = await request.form(max_files=files, max_fields=len(fields) + 1)
    extra = sorted(set(form.keys()) - fields)
    if extra:
        raise ApiError(
            422, "unexpected_field", f"unexpected form fields {extra}; known: {sorted(fields)}"
        )
    missing = sorted(required - set(form.keys()))
    if missing:
        raise ApiError(422, "missing_field", f"missing form fields {missing}")
    return form


async def files_of(form, key: str) -> list[bytes]:
    out = []
    for part in form.getlist(key):
        if isinstance(part, str):
            raise ApiError(422, "not_a_file", f"form field {key!r} must be a file upload")
        out.append(await part.read())
    return out


def text_of(form, key: str) -> str | None:
    values = form.getlist(key)
    if len(values) > 1:
        raise ApiError(422, "repeated_field", f"form field {key!r} given {len(values)} times")
    if values and not isinstance(values[0], str):
        raise ApiError(422, "not_text", f"form field {key!r} must be text, not a file")
    return values[0] if values else None


async def one_image(form) -> bytes:
    files = await files_of(form, "image")
    if len(files) != 1:
        raise ApiError(422, "image_count", "send exactly one image per request")
    return files[0]


async def image_body(request: Request) -> bytes:
    """The image of a request: the ``image`` part of a multipart form, or the raw body."""
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("multipart/form-data"):
        return await one_image(await read_form(request, 1, {"image"}, {"image"}))
    if ctype.startswith(RAW_TYPES):
        return await request.body()
    raise ApiError(
        415,
        "unsupported_media_type",
        "send multipart/form-data with an 'image' part, or the image bytes with "
        "Content-Type image/png, image/jpeg or application/octet-stream",
    )


def enrol_fields(form) -> tuple[bool, int | None]:
    """An enrolment form's ``negative`` (true / false) and ``category_id`` (1 .. 2^31 - 1, or
    None: the next free one)."""
    negative = text_of(form, "negative") or "false"
    if negative not in ("true", "false"):
        raise ApiError(
            422, "invalid_parameter", f"negative must be true or false, got {negative[:20]!r}"
        )
    cid_text = text_of(form, "category_id")
    try:
        cid = None if cid_text is None else int(cid_text)
    except ValueError:
        raise ApiError(
            422, "invalid_parameter", f"category_id must be an integer, got {cid_text[:20]!r}"
        ) from None
    if cid is not None and not 0 < cid < 2**31:
        raise ApiError(422, "invalid_parameter", "category_id must be in 1 .. 2^31 - 1")
    return negative == "true", cid
