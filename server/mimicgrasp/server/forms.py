"""The GET form of a grasp request, built from the wire model: each scalar field of
``GraspRequest`` (nested ones by their own name: ``shape``, ``scale``, ``yaw``,
``finger_scale``) is a query parameter with the model's own type, bounds, default and
description. Fields with no scalar form (``object.position``, per-finger scales) need POST.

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


def _leaves(
    model: type[BaseModel], path: tuple[str, ...] = ()
) -> dict[str, tuple[Any, FieldInfo, tuple[str, ...]]]:
    out: dict[str, tuple[Any, FieldInfo, tuple[str, ...]]] = {}
    for name, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out.update(_leaves(ann, (*path, name)))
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
        node[path[-1]] = getattr(query, name)
    try:
        return GraspRequest.model_validate(data)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors()) from exc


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
