"""The OpenAPI document: FastAPI's own, plus what it cannot infer from routes that read raw
bodies and return bytes: the request schema of POST /grasp, the GLB alternative, 304, and
every error status with its RFC 9457 ``application/problem+json`` body.

schemathesis checks the running server against this document (tests/test_schemathesis.py),
so a status or media type the server answers and this table lacks fails the tests.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from mimicgrasp.wire import GraspRequest, Problem

from .errors import GLB, JSON, PROBLEM

WHY: dict[int, str] = {
    401: "Missing or wrong X-API-Key (only when the server has a key).",
    404: "Unknown policy.",
    406: "Accept or format= asks for something other than JSON or GLB.",
    413: "Request body too large.",
    415: "Content-Type is not application/json.",
    422: "The request names a bad value; the detail says which and what was expected.",
    500: "The simulation diverged or the policy misbehaved (never a client mistake).",
    503: "Overloaded, draining or timed out; retry after Retry-After seconds.",
}
# The error statuses each operation can answer.
ERRORS: dict[tuple[str, str], tuple[int, ...]] = {
    ("post", "/grasp"): (401, 404, 406, 413, 415, 422, 500, 503),
    ("get", "/grasp"): (401, 404, 406, 422, 500, 503),
    ("get", "/policies"): (401,),
}


def _add_model(schemas: dict[str, Any], model: type[BaseModel]) -> None:
    schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, sub in schema.pop("$defs", {}).items():
        schemas.setdefault(name, sub)
    schemas[model.__name__] = schema


def openapi_document(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(
        title=app.title,
        version=app.version,
        summary=app.summary,
        description=app.description,
        routes=app.routes,
    )
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for model in (GraspRequest, Problem):
        _add_model(schemas, model)
    for unused in ("HTTPValidationError", "ValidationError"):  # FastAPI's, replaced by Problem
        schemas.pop(unused, None)
    problem = {"$ref": "#/components/schemas/Problem"}
    for path, item in doc["paths"].items():
        for method, op in item.items():
            responses = op.setdefault("responses", {})
            for code in [c for c in responses if c[0] in "45"]:
                del responses[code]
            for code in ERRORS.get((method, path), ()):
                responses[str(code)] = {"description": WHY[code], "content": {PROBLEM: {"schema": problem}}}
    for method in ("get", "post"):
        responses = doc["paths"]["/grasp"][method]["responses"]
        responses["200"]["content"][GLB] = {"schema": {"type": "string", "format": "binary"}}
        responses["304"] = {"description": "Not modified: If-None-Match matched the ETag."}
    ready = doc["paths"]["/readyz"]["get"]["responses"]
    ready["200"] = ready["503"] = {
        "description": "Ready (200) or not (503: loading, no policy, or draining after SIGTERM).",
        "content": {JSON: {"schema": {"$ref": "#/components/schemas/Readiness"}}},
    }
    ready["503"] = {
        **ready["503"],
        "description": "Not ready: loading, no policy, or draining after SIGTERM.",
    }
    schemas["Readiness"] = {
        "type": "object",
        "required": ["status", "policies"],
        "properties": {
            "status": {"type": "string", "enum": ["ready", "not ready"]},
            "policies": {"type": "array", "items": {"type": "string"}},
        },
    }
    doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"] = {
        "text/plain": {"schema": {"type": "string"}}
    }
    app.openapi_schema = doc
    return doc
