"""The project's error tree (hil.errors) as JSON responses, mapped once here: SetupInvalid 422
with the `errors` list of {field, reason} that `hil run --json` prints, NotFound 404, Busy 409
with the holder, IllegalStateMove 409 with the state and the allowed moves, RigFailed 409
with the loop's reason, any other
HilError 400; a TimeoutError (the loop did not answer a command in time) 504 with its words.
FastAPI's own refusals of a request (a body or a query that does not fit the
route's model) become a SetupInvalid in the same words."""

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from hil.errors import (
    Busy,
    FieldError,
    HilError,
    IllegalStateMove,
    NotFound,
    RigFailed,
    SetupInvalid,
)

STATUS = ((SetupInvalid, 422), (NotFound, 404), (Busy, 409), (IllegalStateMove, 409),
          (RigFailed, 409), (HilError, 400))


def status_of(exc: HilError) -> int:
    return next(code for kind, code in STATUS if isinstance(exc, kind))


def request_errors(exc: RequestValidationError) -> SetupInvalid:
    """FastAPI's validation errors as {field, reason}: the field's path without the part of
    the request it came from (`body`, `query`, `path`), items as `[i]`."""
    errors = []
    for e in exc.errors():
        loc = list(e.get("loc", ()))
        where = loc.pop(0) if loc else "request"
        path = ""
        for part in loc:
            path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else part)
        errors.append(FieldError(path or str(where), e.get("msg", "invalid")))
    return SetupInvalid(errors or [FieldError("request", "invalid")])


def install(app: FastAPI):
    """The exception handlers of the module's docstring."""

    async def hil_error(_request: Request, exc: HilError):
        return JSONResponse(exc.to_dict(), status_code=status_of(exc))

    async def invalid_request(_request: Request, exc: RequestValidationError):
        return JSONResponse(request_errors(exc).to_dict(), status_code=422)

    async def http_error(_request: Request, exc: HTTPException):
        return JSONResponse({"error": type(exc).__name__, "detail": exc.detail},
                            status_code=exc.status_code, headers=exc.headers)

    async def no_answer(_request: Request, exc: TimeoutError):
        return JSONResponse({"error": "Timeout", "detail": str(exc) or "no answer in time"},
                            status_code=504)

    app.add_exception_handler(HilError, hil_error)
    app.add_exception_handler(TimeoutError, no_answer)
    app.add_exception_handler(RequestValidationError, invalid_request)
    app.add_exception_handler(HTTPException, http_error)


# The 422 body as documented in the OpenAPI document, instead of FastAPI's own shape (which
# the handlers above never send): a client and schemathesis check the real one.
SETUP_INVALID_SCHEMA = {
    "title": "SetupInvalid", "type": "object",
    "required": ["error", "errors", "field", "reason"],
    "properties": {
        "error": {"type": "string",
                  "description": "the error's kind: SetupInvalid or one of its kinds"},
        "errors": {"type": "array", "minItems": 1, "items": {
            "type": "object", "required": ["field", "reason"],
            "properties": {"field": {"type": "string"}, "reason": {"type": "string"}}}},
        "field": {"type": "string", "description": "the first error's field"},
        "reason": {"type": "string", "description": "the first error's reason"}}}


def document(app: FastAPI):
    """The OpenAPI document with the 422 body the service sends (SETUP_INVALID_SCHEMA)."""
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = generate()
            schemas = schema.get("components", {}).get("schemas", {})
            schemas["HTTPValidationError"] = SETUP_INVALID_SCHEMA
            schemas.pop("ValidationError", None)
        return app.openapi_schema

    app.openapi = openapi
