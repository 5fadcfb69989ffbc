"""The GET form of a grasp request, built from the wire model: each scalar field of
``GraspRequest`` (nested ones by their own name: ``shape``, ``scale``, ``yaw``,
``finger_scale``) is a query parameter with the model's own type, bounds, default and
description. A field of a fixed number of numbers (``size``, ``orientation``, ``position``)
is one parameter of comma-separated numbers: ``size=0.05,0.05,0.12``; the wire model checks
each. Per-finger scales need POST.

As strict as the body: an unknown parameter or a repeated one is a 422 naming it."""

from __future__ import annotations

import types
from typing import Annotated, Any, Literal, Union, get_args, get_origin
from urllib.parse import parse_qsl

from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model
from pydantic.fields import FieldInfo

from mimicgrasp.wire import GraspRequest

from .headers import FORMATS


def _scalar(ann: Any) -> Any | None:
    """``ann`` if it is a scalar type, its first scalar member if it is a union, else None."""
    origin = get_origin(ann)
    if origin is Annotated:
        return ann if _scalar(get_args(ann)[0]) is not None else None
    if origin in (Union, types.UnionType):
        return next((s for a in get_args(ann) if (s := _scalar(a)) is not None), None)
    if origin is Literal or ann in (int, float, str, bool):
        return ann
    return None


def _numbers(ann: Any) -> int | None:
    """n if ``ann`` (or its non-None union member) is a tuple of n numbers, else None."""
    if get_origin(ann) in (Union, types.UnionType):
        members = [a for a in get_args(ann) if a is not type(None)]
        return _numbers(members[0]) if len(members) == 1 else None
    if get_origin(ann) is tuple:
        args = get_args(ann)
        base = [get_args(a)[0] if get_origin(a) is Annotated else a for a in args]
        return len(args) if args and Ellipsis not in args and all(b is float for b in base) else None
    return None


# Query parameters of n comma-separated numbers, by name: n.
NUMBER_LISTS: dict[str, int] = {}


def _leaves(
    model: type[BaseModel], path: tuple[str, ...] = ()
) -> dict[str, tuple[Any, FieldInfo, tuple[str, ...]]]:
    out: dict[str, tuple[Any, FieldInfo, tuple[str, ...]]] = {}
    for name, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out.update(_leaves(ann, (*path, name)))
            continue
        n = _numbers(ann)
        if n is not None:
            NUMBER_LISTS[name] = n
            text = f"{n} comma-separated numbers: {field.description or ''}"
            out[name] = (str | None, FieldInfo(default=None, description=text), (*path, name))
            continue
        scalar = _scalar(ann)
        if scalar is None:
            continue
        if scalar is ann:
            out[name] = (ann, FieldInfo.merge_field_infos(field), (*path, name))
        else:  # a union's scalar member: its own constraints, the field's default and text
            info = FieldInfo(default=field.default, description=field.description)
            out[name] = (scalar, info, (*path, name))
    return out


LEAVES = _leaves(GraspRequest)
# Where each query parameter goes in the request body.
PATHS = {name: path for name, (_, _, path) in LEAVES.items()}

GraspQuery: type[BaseModel] = create_model(  # type: ignore[call-overload]
    "GraspQuery",
    __config__=ConfigDict(extra="forbid"),
    **{name: (ann, info) for name, (ann, info, _) in LEAVES.items()},
    format=(
        str | None,
        Field(
            None, description="Response format; overrides Accept.", json_schema_extra={"enum": list(FORMATS)}
        ),
    ),
)


def to_request(query: BaseModel) -> GraspRequest:
    """The body the query stands for, validated by the wire model."""
    data: dict[str, Any] = {}
    for name, path in PATHS.items():
        node = data
        for part in path[:-1]:
            node = node.setdefault(part, {})
        value = getattr(query, name)
        if name in NUMBER_LISTS:
            if value is None:
                continue  # the model's default
            value = _split(name, value)
        node[path[-1]] = value
    try:
        return GraspRequest.model_validate(data)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors()) from exc


def _split(name: str, text: str) -> Any:
    """``"0.05,0.05,0.12"`` -> a tuple of floats; the wire model checks count and bounds."""
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        n = NUMBER_LISTS[name]
        error = {
            "type": "numbers",
            "loc": ("query", name),
            "msg": f"expected {n} comma-separated numbers",
            "input": text,
        }
        raise RequestValidationError([error]) from None


def repeated_parameters(query_string: bytes) -> list[dict[str, Any]]:
    """One error per query parameter given more than once (FastAPI would take the last)."""
    seen: dict[str, list[str]] = {}
    for k, v in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True):
        seen.setdefault(k, []).append(v)
    return [
        {
            "type": "repeated",
            "loc": ("query", k),
            "msg": "given more than once; expected one value",
            "input": v,
        }
        for k, v in seen.items()
        if len(v) > 1
    ]


def parse_query(query_string: bytes) -> tuple[GraspRequest, str | None]:
    """What the cache-hit path reads from a GET: the request and ``format=``. Raises on
    anything the route would refuse (the route then answers)."""
    if repeated_parameters(query_string):
        raise ValueError("repeated query parameters")
    query = GraspQuery.model_validate(dict(parse_qsl(query_string.decode("latin-1"), keep_blank_values=True)))
    return to_request(query), getattr(query, "format", None)
